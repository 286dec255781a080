//! Dynamic-environment methods (docs/methods.md §F–§H): per-cell evidence sequences ([`sequence`],
//! from the per-step counts of `evidence::steps` under the count emission of [`emission`]) and the
//! per-cell HMM ([`hmm`]); `fieldmap map dynamic` runs them and writes the
//! layers of DESIGN.md with previews and a report.

pub mod emission;
pub mod hmm;
pub mod hmm_grf;
pub mod hmm_mrf;
pub mod map_em;
pub mod sequence;
pub mod trace;

use crate::error::Result;
use crate::evidence::Backend;
use crate::grid::LayerSet;
use crate::mapping::SourceConfig;

use hmm::{EmReport, HmmConfig};
use sequence::{Sequences, Step};

/// The dynamic methods the CLI offers (`--method`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum DynamicMethod {
    /// A 2-state HMM per cell fitted by Baum–Welch EM (§F, Algorithm 4).
    Hmm,
    /// The HMMs with a Gaussian MRF prior over the log-odds transition maps, MAP-EM over all cells
    /// jointly (§G, Algorithm 5): predicts the dynamics of unobserved cells.
    HmmMrf,
    /// The HMMs with Gaussian random field priors over the log-odds transition maps (§H,
    /// Algorithm 6, its two-stage variant): EM on the observed cells, then one GP regression per
    /// map on local maps (both backends) whose posterior mean sets every cell's parameters — pulls
    /// sparsely observed cells towards their neighbours, predicts unobserved ones, and writes the
    /// posterior variances.
    HmmGrf,
}

/// A dynamic run's configuration: the grid, log and sensor as for static maps, plus the time step
/// and the HMM's parameters.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DynamicConfig {
    /// The log, its reading and sensor, the grid.
    pub source: SourceConfig,
    /// Method.
    pub method: DynamicMethod,
    /// Time step.
    pub step: Step,
    /// HMM parameters.
    pub hmm: HmmConfig,
    /// The count emission: fitted to the log, or given.
    pub emission: emission::EmissionChoice,
    /// Codes held in memory at once (`None`: [`CODES_BUDGET_BYTES`]); past it, bands of rows.
    pub codes_budget_bytes: Option<u64>,
    /// The MRF prior of `hmm-mrf`.
    pub mrf: hmm_mrf::HmmMrfConfig,
    /// The GRF prior of `hmm-grf`.
    pub grf: hmm_grf::HmmGrfConfig,
}

/// What a dynamic run produced.
pub struct DynamicRun {
    /// The sequences (kept for experiments and tests) — of the last band when the cells were
    /// processed in bands; `None` for a merged tile job.
    pub sequences: Option<Sequences>,
    /// The log's time steps (the same in every band).
    pub steps: sequence::StepStats,
    /// Layers of the output.
    pub layers: LayerSet,
    /// EM's report.
    pub em: EmReport,
    /// Seconds counting and coding the sequences (the emission's fit included).
    pub sequences_s: f64,
    /// The emission used and how it was chosen.
    pub emission: emission::EmissionReport,
    /// The prior probability of a dynamic cell, per band.
    pub prior_dynamic: Vec<f64>,
    /// Bands of rows the cells were processed in (1: all at once).
    pub bands: usize,
    /// `hmm-mrf`: MAP-EM's report per band.
    pub mrf: Vec<hmm_mrf::HmmMrfReport>,
    /// `hmm-grf`: the GRF step's report per band.
    pub grf: Vec<hmm_grf::HmmGrfReport>,
}

/// What [`fit`] produced on one set of sequences.
pub struct Fit {
    /// The method's layers (p01, p10, occupancy, expected_duration, class, observations, and
    /// `predicted` / the variances where the method has them).
    pub layers: LayerSet,
    /// The prior probability of a dynamic cell the model selection used (fitted unless given).
    pub prior_dynamic: f64,
    /// What the model selection needs per cell (a banded run refits the prior to all bands).
    pub selection: hmm::Selection,
    /// EM's report (for `hmm-mrf` and `hmm-grf`: filled from theirs, time = the whole method's).
    pub em: EmReport,
    /// `hmm-mrf`: MAP-EM's report.
    pub mrf: Option<hmm_mrf::HmmMrfReport>,
    /// `hmm-grf`: the GRF step's report.
    pub grf: Option<hmm_grf::HmmGrfReport>,
}

/// Fit `cfg.method` to `seqs` on `backend` (`watch`: cells whose optimisation `hmm-mrf` traces).
/// [`run_dynamic`] calls it per band; experiments call it on sequences they have edited.
pub fn fit(
    seqs: &Sequences,
    cfg: &DynamicConfig,
    backend: Backend,
    watch: &[usize],
    progress: &indicatif::ProgressBar,
) -> Result<Fit> {
    Ok(match cfg.method {
        DynamicMethod::Hmm => {
            let (cells, em) = hmm::run_em(seqs, &cfg.hmm, backend, progress)?;
            let (layers, prior_dynamic, selection) = hmm::layers(seqs, &cells, &cfg.hmm, false);
            Fit {
                layers,
                prior_dynamic,
                selection,
                em,
                mrf: None,
                grf: None,
            }
        }
        DynamicMethod::HmmMrf => {
            let (cells, r) =
                hmm_mrf::run_hmm_mrf(seqs, &cfg.hmm, &cfg.mrf, backend, watch, progress)?;
            let em = EmReport {
                cells_estimated: cells.iter().filter(|c| c.n_obs > 0).count() as u64,
                iterations_max: r.iterations,
                iterations_mean: r.iterations as f64,
                loglik_total: cells.iter().map(|c| c.loglik as f64).sum(),
                observations: seqs.observed.iter().map(|&n| n as u64).sum(),
                cell_steps: seqs.geometry.len() as u64 * seqs.n_steps as u64,
                em_s: r.seconds,
                ..EmReport::default()
            };
            let (layers, prior_dynamic, selection) = hmm::layers(seqs, &cells, &cfg.hmm, true);
            Fit {
                layers,
                prior_dynamic,
                selection,
                em,
                mrf: Some(r),
                grf: None,
            }
        }
        DynamicMethod::HmmGrf => {
            let (cells, var, r) =
                hmm_grf::run_hmm_grf(seqs, &cfg.hmm, &cfg.grf, backend, progress)?;
            let (mut layers, prior_dynamic, selection) = hmm::layers(seqs, &cells, &cfg.hmm, true);
            layers.push(hmm_grf::U_VAR, var.u);
            layers.push(hmm_grf::V_VAR, var.v);
            // EM covers step 1; its time here is the whole method's.
            let em = EmReport {
                em_s: r.seconds,
                ..r.em.clone()
            };
            Fit {
                layers,
                prior_dynamic,
                selection,
                em,
                mrf: None,
                grf: Some(r),
            }
        }
    })
}
