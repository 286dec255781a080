//! What a hyperparameter fit reports (`report.json` → `calibrated.fit` / `grf.fit`): below the
//! methods whose reports carry it and the fit that fills it ([`super::fit`]).

use super::beam_model::SensorRates;

/// One candidate of the search.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FitPoint {
    /// β.
    pub beta: f64,
    /// Registration spread, metres.
    pub reg_sigma: f64,
    /// MRF methods: λ (0 for grf).
    pub lambda: f64,
    /// Sensor rates.
    pub rates: SensorRates,
    /// GRF only: ℓ in metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ell: Option<f64>,
    /// GRF only: `s_f²`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sf2: Option<f64>,
    /// Mean held-out log likelihood per beam-cell incidence (higher is better).
    pub heldout_log_lik: f64,
    /// Newton steps of the candidate's map.
    pub newton_steps: usize,
    /// Seconds for the candidate.
    pub seconds: f64,
}

/// What the fit did (`report.json` → `calibrated.fit` / `grf.fit`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FitReport {
    /// Every candidate, in the order evaluated: the search curve.
    pub curve: Vec<FitPoint>,
    /// Index of the chosen candidate in `curve`.
    pub best: usize,
    /// Columns `c0..c1`, rows `k0..k1` of the window fitted on (`None`: the whole grid).
    pub window: Option<[u32; 4]>,
    /// Validation beam-cell incidences in the fitted region.
    pub valid_incidences: f64,
    /// Seconds for the whole fit.
    pub seconds: f64,
}
