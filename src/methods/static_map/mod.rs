//! Static-environment methods. `ogm` is the classical baseline; `mrf-filter`, `mrf-predict` and `grf`
//! (ALGORITHMS.md §C–§E) plug in here with the same input (counts) and output (layers).

pub mod ogm;

/// The static methods the CLI offers (`--method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum StaticMethod {
    /// Classical log-odds occupancy grid (ALGORITHMS.md §A).
    Ogm,
}

impl StaticMethod {
    /// The CLI spelling.
    pub fn name(&self) -> &'static str {
        match self {
            StaticMethod::Ogm => "ogm",
        }
    }
}
