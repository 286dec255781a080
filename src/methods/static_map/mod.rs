//! Static-environment methods. `ogm` is the classical baseline; `mrf-filter`, `mrf-predict` and `grf`
//! (docs/methods.md §C–§E) plug in here with the same input (counts) and output (layers).

pub mod beam_model;
pub mod fit;
pub mod fit_report;
pub mod grf;
pub mod grf_band;
pub mod grf_envelope;
pub mod grf_laplace;
pub mod grf_solve;
pub mod grf_tiles;
pub mod laplace;
pub mod mrf;
pub mod ogm;
pub mod schwarz;

/// The static methods the CLI offers (`--method`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum StaticMethod {
    /// Classical log-odds occupancy grid (docs/methods.md §A).
    Ogm,
    /// MRF-based filter of the log-odds field (§C, Algorithm 1).
    MrfFilter,
    /// MRF-based prediction of observed and unobserved cells (§D, Algorithm 2).
    MrfPredict,
    /// GRF (Gaussian-process) prediction on local maps by the recursive update (§E, Algorithm 3).
    Grf,
}

impl StaticMethod {
    /// Does the method estimate every cell (so previews show unobserved cells too)? The ROS export
    /// still marks unobserved cells unknown: a prediction is not evidence for a planner.
    pub fn estimates_every_cell(&self) -> bool {
        !matches!(self, StaticMethod::Ogm)
    }

    /// Can the method run in row bands (`crate::banded`)? Per-cell and short-range methods only.
    pub fn bands(&self) -> bool {
        matches!(self, StaticMethod::Ogm | StaticMethod::MrfFilter)
    }

    /// The CLI spelling.
    pub fn name(&self) -> &'static str {
        match self {
            StaticMethod::Ogm => "ogm",
            StaticMethod::MrfFilter => "mrf-filter",
            StaticMethod::MrfPredict => "mrf-predict",
            StaticMethod::Grf => "grf",
        }
    }
}
