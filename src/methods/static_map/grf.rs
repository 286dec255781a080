//! `grf` (docs/methods.md §E, the thesis's Algorithm 3): the log-odds field as a Gaussian random field,
//! observed at the observed cells with independent noise, predicted on local maps by the recursive
//! inversion-free update (`grf_update`, E.3) — at the evidence resolution or finer.
//!
//! Choices where the spec is open:
//! * Observations: the per-cell log-odds observation of §B and its noise (`--noise summed`: `y_i`
//!   with σ²; `averaged`: `y_i/n_i` with σ²/n_i) — the same data the MRF methods see. Every observed
//!   cell is one (fused) observation at its centre.
//! * Local maps (E.4): cores of `tile × tile` evidence cells; training points are the observed cells
//!   of the core dilated by `margin = ceil(c·ℓ/r)` cells (`c` = 3 SE, 5 OU, and **3** for the
//!   compact kernels, not the spec's 1: with noisy observations the posterior mean
//!   `K*ᵀ(K + Σ)⁻¹y` reaches past the support, because `(K + Σ)⁻¹` is dense even when `K` is
//!   sparse, so a support-wide margin is not exact. Measured on the simulated scene, Wendland at
//!   ℓ = 3r, tiles 4/8 vs 16: max |Δ log odds| 0.28 at c = 1, 0.105 at 2, 0.0089 at 3, 0.0013 at
//!   4 — geometric decay; c = 3 keeps the error under 1e-2 log odds, 2.2e-3 in p). Test points are the
//!   core's cells split `ρ × ρ` (`--query-resolution r/ρ`). A local map with more than
//!   [`MAX_TRAIN`] observed cells keeps the ones nearest the core (counted in the report).
//! * `s_f² = max(1, var(y))` over observed cells unless `--sf2`; μ₀ = 0 (p = 0.5); ℓ = 2r for SE
//!   and OU (E.5), 3r for the compact kernels (ℓ is their support radius: at 2r a cell would only
//!   see its immediate neighbours).
//! * Default kernel **Wendland**, not the spec's SE, for two measured reasons (tests/methods.rs and
//!   the demo's `grf_kernel` sweep, simulated scene, summed noise): (1) SE truncated at its margin
//!   3ℓ is not tile-independent on real-looking data — the summed log odds reach ±67 with σ² = 1,
//!   so SE's posterior mean in unobserved cells is an extrapolation that moves by up to 3.5 log
//!   odds (0.70 in p; p99 0.63 log odds) between tile sizes, still 0.25 at 8ℓ; Wendland's error
//!   at its margin is 0.009 log odds (below). (2) At the spec defaults SE scores 0.264 MSE on
//!   unobserved cells, worse than "unknown = 0.5" (0.25); Wendland at 3r scores 0.221.
//! * Core side `T` chosen by a cost model ([`auto_tile`]; the spec suggests 16): the tile size only
//!   trades work, not results (up to the margin's error). Per query cell the recursion costs about
//!   `M²·|P| / T²ρ²` element updates with `M ≈ (T + 2·margin)²·(observed fraction)`; at the
//!   defaults and 37 % observed that picks T = 8 at ρ = 1 and T = 4 at ρ = 5.
//! * Tiles are processed one row of tiles at a time, so memory stays at one row of local maps.

use faer::linalg::solvers::Solve as _;
use faer::{Mat, Side};
use kernels_ref::types::{GrfParams, GrfTile, grf_kernel};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::evidence::{Backend, Counts};
use crate::grid::{GridGeometry, LayerSet, RowBand};
use crate::methods::static_map::beam_model::{EvidenceModel, SensorRates};
use crate::methods::static_map::grf_solve::{GrfSolver, Layout, grf_update_cholesky};
use crate::methods::static_map::mrf::{FitMode, NoiseModel, observations};
use crate::methods::static_map::ogm::{OgmParams, sigmoid};

/// Most training points of one local map (the GPU kernel's workgroup staging array).
pub const MAX_TRAIN: u32 = crate::gpu::grf::GRF_MAX_TRAIN;

/// Covariance function (docs/methods.md E.1).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum GrfKernel {
    /// Squared exponential `s_f² exp(−d²/2ℓ²)`.
    Se,
    /// Ornstein–Uhlenbeck `s_f² exp(−d/ℓ)`.
    Ou,
    /// Euclidean triangle `s_f² (1 − d/ℓ)₊`: NOT positive definite in 2-D (variances may go
    /// negative; they are clamped at 0). Offered to reproduce the thesis; prefer `wendland`.
    Triangle,
    /// Tensor-product triangle `s_f² (1 − |dx|/ℓ)₊ (1 − |dy|/ℓ)₊`: compact, valid in 2-D.
    TensorTriangle,
    /// Wendland `s_f² (1 − d/ℓ)₊⁴ (4d/ℓ + 1)`: compact, valid in 2-D (the default compact kernel).
    Wendland,
}

impl GrfKernel {
    /// The code of `kernels_ref::types::grf_kernel`.
    pub fn code(self) -> u32 {
        match self {
            GrfKernel::Se => grf_kernel::SE,
            GrfKernel::Ou => grf_kernel::OU,
            GrfKernel::Triangle => grf_kernel::TRIANGLE,
            GrfKernel::TensorTriangle => grf_kernel::TENSOR_TRIANGLE,
            GrfKernel::Wendland => grf_kernel::WENDLAND,
        }
    }

    /// Default ℓ in evidence cells: 2 for SE and OU (E.5), 3 for the compact kernels, whose ℓ is
    /// the support radius.
    pub fn default_ell_cells(self) -> f64 {
        match self {
            GrfKernel::Se | GrfKernel::Ou => 2.0,
            _ => 3.0,
        }
    }

    /// The margin factor of the calibrated model (bernoulli evidence): 1.5 for the compact kernels.
    /// Its pseudo-observations are precise where a cell saw many beams (noise `1/(n σ(1−σ))`), so
    /// the posterior forgets distant training points faster than under the summed model's unit
    /// noise. Measured on the Intel log (Wendland): at ℓ = 4.5 cells the map at c = 2 differs from
    /// c = 3 by at most 4.3e-3 in log odds (p99 1.1e-3) at a fifth of the cost (69 s against 316 s)
    /// and c = 1.5 by 1.1e-2; at ℓ = 6 cells c = 1.5 differs from c = 2 by at most 2.3e-2 (p99
    /// 1.1e-3; 81 s against about 300 s). The held-out scores agree to four digits in every case.
    /// SE and OU keep their margins (not measured under this model).
    pub fn calibrated_margin_factor(self) -> f64 {
        match self {
            GrfKernel::Se => 3.0,
            GrfKernel::Ou => 5.0,
            _ => 1.5,
        }
    }

    /// Margin factor `c` of E.4: training points beyond `c·ℓ` contribute (almost) nothing.
    pub fn margin_factor(self) -> f64 {
        match self {
            GrfKernel::Se => 3.0,
            GrfKernel::Ou => 5.0,
            _ => 3.0,
        }
    }
}

/// Parameters of `grf`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GrfConfig {
    /// Observation model (the calibrated beam likelihood by default).
    pub evidence: EvidenceModel,
    /// Fit ℓ, `s_f²` and the registration spread from the log (bernoulli evidence only).
    pub fit: FitMode,
    /// Registration-error spread σ in metres (bernoulli evidence).
    pub reg_sigma: f64,
    /// The sensor's false-hit and missed-hit rates in the beam likelihood (bernoulli evidence).
    pub rates: SensorRates,
    /// Which of ℓ, `s_f²`, σ_reg the user fixed (the fit leaves those alone).
    pub fixed: GrfFixed,
    /// Covariance function.
    pub kernel: GrfKernel,
    /// Length-scale ℓ in metres (`None`: [`GrfKernel::default_ell_cells`] evidence cells).
    pub ell: Option<f64>,
    /// Signal variance `s_f²` (`None`: max(1, var(y)) over observed cells).
    pub sf2: Option<f64>,
    /// Observation noise variance σ².
    pub sigma2: f64,
    /// Observation noise model (as for the MRF methods).
    pub noise: NoiseModel,
    /// Prior mean μ₀ (log odds).
    pub mu0: f64,
    /// Core side of a local map, evidence cells (`None`: [`auto_tile`], the cheapest by the cost
    /// model).
    pub tile: Option<u32>,
    /// Margin factor `c` (`None`: the kernel's, see [`GrfKernel::margin_factor`]).
    pub margin_factor: Option<f64>,
    /// Test points per evidence cell side ρ (the query resolution is `r/ρ`).
    pub refine: u32,
    /// The CPU's local-map solver.
    pub solver: GrfSolver,
}

/// GRF parameters the user set explicitly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct GrfFixed {
    /// ℓ (`--ell`).
    pub ell: bool,
    /// `s_f²` (`--sf2`).
    pub sf2: bool,
    /// σ_reg (`--reg-sigma`).
    pub reg_sigma: bool,
    /// μ₀ (`--mu0`).
    pub mu0: bool,
    /// The sensor rates (`--false-hit`, `--missed-hit`).
    pub rates: bool,
}

impl Default for GrfConfig {
    fn default() -> Self {
        GrfConfig {
            evidence: EvidenceModel::Bernoulli,
            fit: FitMode::Auto,
            reg_sigma: 0.0,
            rates: SensorRates::default(),
            fixed: GrfFixed::default(),
            kernel: GrfKernel::Wendland,
            ell: None,
            sf2: None,
            sigma2: 1.0,
            noise: NoiseModel::Summed,
            mu0: 0.0,
            tile: None,
            margin_factor: None,
            refine: 1,
            solver: GrfSolver::Cholesky,
        }
    }
}

impl GrfConfig {
    /// The thesis's GRF (summed evidence, E.5's defaults but the Wendland kernel, nothing fitted).
    pub fn summed() -> Self {
        GrfConfig {
            evidence: EvidenceModel::Summed,
            fit: FitMode::Off,
            ..GrfConfig::default()
        }
    }

    /// Reject parameters outside their domain.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Param(m));
        let pos = |v: Option<f64>| v.is_none_or(|v| v.is_finite() && v > 0.0);
        if !pos(self.ell) || !pos(self.sf2) || !pos(Some(self.sigma2)) {
            return bad(format!(
                "--ell, --sf2 and --sigma2 must be positive, got {:?}, {:?}, {}",
                self.ell, self.sf2, self.sigma2
            ));
        }
        self.rates.validate()?;
        if !self.mu0.is_finite() || !self.margin_factor.is_none_or(|c| c.is_finite() && c >= 0.0) {
            return bad("μ₀ and the margin factor must be finite (margin ≥ 0)".into());
        }
        if !self.tile.is_none_or(|t| (1..=4096).contains(&t)) || !(1..=64).contains(&self.refine) {
            return bad(format!(
                "--grf-tile must be 1..=4096 and the refinement 1..=64, got {:?} and {}",
                self.tile, self.refine
            ));
        }
        Ok(())
    }

    /// Margin in evidence cells.
    pub fn margin_cells(&self, resolution: f64) -> u32 {
        let c = self.margin_factor.unwrap_or_else(|| {
            if self.evidence == EvidenceModel::Bernoulli {
                self.kernel.calibrated_margin_factor()
            } else {
                self.kernel.margin_factor()
            }
        });
        (c * self.ell_cells(resolution)).ceil() as u32
    }

    /// ℓ in evidence cells.
    pub fn ell_cells(&self, resolution: f64) -> f64 {
        self.ell
            .map_or(self.kernel.default_ell_cells(), |l| l / resolution)
    }
}

/// The core side `T` of the local maps that makes the recursion cheapest, by its cost model: a
/// local map conditions on `M ≈ f·(T + 2·margin)²` training points (`f` the observed fraction,
/// capped at [`MAX_TRAIN`]) and each step touches `M` rows of `|P| = M + T²ρ²` points, so the work
/// per query cell is `M²·(M + T²ρ²) / (T²ρ²)`. Small tiles repeat the margin's training points;
/// large ones pay for `M²` growing faster than the core. Typical answers: 8 at ρ = 1, 4 at ρ = 5.
///
/// Only sides whose whole dilated region fits [`MAX_TRAIN`] are candidates (local maps past it drop
/// their farthest training points, which changes the result): the observed fraction of a region
/// can be far above the map's. If none fits (margins over ~16 cells), every side truncates and the
/// cheapest one is taken.
pub fn auto_tile(observed_fraction: f64, margin: u32, refine: u32) -> u32 {
    let f = observed_fraction.clamp(0.01, 1.0);
    cheapest_side(margin, |t, region| {
        let m = (f * region).min(MAX_TRAIN as f64);
        let nq = ((t * refine) as f64).powi(2);
        m * m * (m + nq) / nq
    })
}

/// The side of {2, 4, …, 64} with the least `cost(T, (T + 2·margin)²)` among those whose dilated
/// region fits [`MAX_TRAIN`]. With a margin so wide that even the smallest region passes it, every
/// local map is truncated anyway: then the cheapest side (large cores share the truncated training
/// set).
fn cheapest_side(margin: u32, cost: impl Fn(u32, f64) -> f64) -> u32 {
    const SIDES: [u32; 6] = [2, 4, 8, 16, 32, 64];
    let region = |t: u32| ((t + 2 * margin) as f64).powi(2);
    let cheapest = |ts: &mut dyn Iterator<Item = u32>| {
        ts.min_by(|&a, &b| cost(a, region(a)).total_cmp(&cost(b, region(b))))
    };
    cheapest(&mut SIDES.into_iter().filter(|&t| region(t) <= MAX_TRAIN as f64))
        .or_else(|| cheapest(&mut SIDES.into_iter()))
        .expect("non-empty")
}

/// The core side `T` for the CPU's Cholesky solvers (`grf_solve.rs`, the CPU default), by their
/// cost model — [`auto_tile`]'s is the recursion's. With `M ≈ f·(T + 2·margin)²` training points
/// and `Q = T²ρ²` query cells a local map costs, in multiply-adds:
/// * under a compact kernel of support `s` cells (`support`), the envelope factorisation: rows
///   reach back `len ≈ f·(T + 2·margin)·(s + 1)` points (the points within `s` rows above), so
///   `M·len²/2` for the factor and `M·Q` for the mean;
/// * otherwise the dense factorisation, `M³/3 + M·Q`.
///
/// The variance (`2·Q·Σ len` or `M²·Q`) is left out: Newton's regressions compute it only at the
/// mode, one regression in four to seven. Per query cell the factor dominates and falls with `T`
/// until `T ≈ 2·margin` (the margin's points are shared by a larger core), so the answer is
/// usually the largest side whose region fits [`MAX_TRAIN`]: 16 for the calibrated `grf` on the
/// real logs (margin 10), where [`auto_tile`] gives 8 — measured on the Intel log, 73.7 s against
/// 101.8 s end to end, every fit candidate's held-out score equal to 5 digits.
pub fn auto_tile_cholesky(
    observed_fraction: f64,
    margin: u32,
    refine: u32,
    support: Option<f64>,
) -> u32 {
    let f = observed_fraction.clamp(0.01, 1.0);
    cheapest_side(margin, |t, region| {
        let m = (f * region).min(MAX_TRAIN as f64);
        let nq = ((t * refine) as f64).powi(2);
        let factor = match support {
            Some(s) => {
                let len = (f * region.sqrt() * (s + 1.0)).min(m);
                m * len * len / 2.0
            }
            None => m * m * m / 3.0,
        };
        (factor + m * nq) / nq
    })
}

/// The core side of the calibrated `grf`'s passes when the user gave none: [`auto_tile_cholesky`]
/// where the CPU's Cholesky solvers run the local maps, else [`auto_tile`] (the recursion, on
/// either backend). The thesis's one-pass `grf` (`prepare`) keeps [`auto_tile`]: `fieldmap bench
/// --grf` compares the two solvers on its local maps.
pub(crate) fn default_tile(
    backend: Backend,
    solver: GrfSolver,
    params: &GrfParams,
    observed_fraction: f64,
    margin: u32,
    refine: u32,
) -> u32 {
    match (backend, solver) {
        (Backend::Cpu, GrfSolver::Cholesky) => auto_tile_cholesky(
            observed_fraction,
            margin,
            refine,
            super::grf_envelope::y_support(params),
        ),
        _ => auto_tile(observed_fraction, margin, refine),
    }
}

/// The refinement ρ for a query resolution: `r/q` must be a whole number (within 1e-6).
pub fn refine_for(resolution: f64, query_resolution: Option<f64>) -> Result<u32> {
    let Some(q) = query_resolution else {
        return Ok(1);
    };
    let rho = resolution / q;
    if !(q.is_finite() && q > 0.0) || rho < 1.0 - 1e-9 || (rho - rho.round()).abs() > 1e-6 * rho {
        return Err(Error::Param(format!(
            "--query-resolution {q} must divide the evidence resolution {resolution} a whole number of times"
        )));
    }
    Ok(rho.round() as u32)
}

/// What a `grf` run did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GrfReport {
    /// Local maps.
    pub tiles: usize,
    /// Local maps that had more than [`MAX_TRAIN`] observed cells (the farthest were left out).
    pub tiles_truncated: usize,
    /// Training points over all local maps (observations conditioned on).
    pub observations: u64,
    /// Rank-1 updates × points touched: `Σ_tiles Σ_k (M − k)·|P|`, the recursion's element updates.
    pub element_updates: f64,
    /// Floating-point operations of the recursion (≈ 2 per element update, + 4 per point and step).
    pub flops: f64,
    /// Seconds in the update kernel.
    pub kernel_s: f64,
    /// Margin, evidence cells.
    pub margin_cells: u32,
    /// ℓ, evidence cells.
    pub ell_cells: f64,
    /// `s_f²` used.
    pub sf2: f64,
    /// ρ.
    pub refine: u32,
    /// Core side of the local maps, evidence cells.
    pub tile: u32,
    /// The calibrated model's Newton iteration (bernoulli evidence).
    pub newton: Option<super::grf_laplace::GrfNewtonReport>,
    /// The hyperparameter fit (`--fit auto`).
    pub fit: Option<super::fit_report::FitReport>,
    /// μ₀ used (log odds).
    pub mu0: f64,
    /// Registration spread used, metres.
    pub reg_sigma: f64,
}

/// The local maps of one row of tiles: kernel inputs.
struct TileBatch {
    tiles: Vec<GrfTile>,
    points: Vec<[f32; 2]>,
    obs: Vec<[f32; 2]>,
    /// Per tile: the core's first evidence column and row, and its size.
    cores: Vec<(u32, u32, u32, u32)>,
}

/// Run `grf` on evidence `counts`: layers `probability`, `logodds`, `variance` on the query grid
/// (evidence grid refined `cfg.refine` times), plus `hits`, `misses`, `observed` of the evidence
/// cell each query cell lies in.
pub fn grf(
    counts: &Counts,
    ogm: &OgmParams,
    cfg: &GrfConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<(LayerSet, GrfReport)> {
    if cfg.evidence == EvidenceModel::Bernoulli {
        cfg.validate()?;
        let (q, mean, var, mut rep) =
            super::grf_laplace::grf_calibrated_field(counts, cfg, backend)?;
        rep.reg_sigma = cfg.reg_sigma;
        let mut set = LayerSet::new(q);
        let (m64, v64): (Vec<f64>, Vec<f64>) = mean
            .iter()
            .zip(&var)
            .map(|(&m, &v)| (m as f64, v as f64))
            .unzip();
        set.push(
            "probability",
            m64.par_iter()
                .zip(&v64)
                .map(|(&m, &v)| super::beam_model::occupancy(m, v, ogm.break_even()) as f32)
                .collect(),
        );
        set.push("logodds", mean);
        set.push("variance", var);
        super::mrf::push_beam_probability(&mut set, &m64, &v64, &cfg.rates);
        push_evidence_layers(&mut set, counts, cfg.refine);
        return Ok((set, rep));
    }
    let Prepared {
        data,
        params,
        margin,
        tile: t,
        mut rep,
    } = prepare(counts, ogm, cfg)?;
    let g = counts.geometry;
    let rho = cfg.refine;
    let q = GridGeometry {
        resolution: g.resolution / rho as f64,
        width: g.width.checked_mul(rho).ok_or_else(too_big)?,
        height: g.height.checked_mul(rho).ok_or_else(too_big)?,
        ..g
    };
    GridGeometry::new(q.origin_x, q.origin_y, q.resolution, q.width, q.height)?;
    let plan = TilePlan {
        tile: t,
        rho,
        margin,
        backend,
        solver: cfg.solver,
    };
    let (mean_q, var_q) = predict_tiles(&g, &data, params, &plan, &mut rep, progress, true)?;
    let mut set = LayerSet::new(q);
    set.push(
        "probability",
        mean_q
            .par_iter()
            .map(|&m| sigmoid(m as f64) as f32)
            .collect(),
    );
    set.push("logodds", mean_q);
    set.push("variance", var_q);
    push_evidence_layers(&mut set, counts, rho);
    Ok((set, rep))
}

/// `hits`, `misses` and `observed` of the evidence cell each query cell of `set` (the evidence grid
/// refined `rho` times) lies in.
pub(crate) fn push_evidence_layers(set: &mut LayerSet, counts: &Counts, rho: u32) {
    let (g, q) = (counts.geometry, set.geometry);
    let parent = |i: usize| {
        let (qr, qc) = (i / q.width as usize, i % q.width as usize);
        (qr / rho as usize) * g.width as usize + qc / rho as usize
    };
    let up = |src: &[u32]| -> Vec<f32> {
        (0..q.len())
            .into_par_iter()
            .map(|i| src[parent(i)] as f32)
            .collect()
    };
    set.push("hits", up(&counts.hits));
    set.push("misses", up(&counts.misses));
    let observed: Vec<u32> = counts
        .hits
        .iter()
        .zip(&counts.misses)
        .map(|(&h, &m)| (h + m > 0) as u32)
        .collect();
    set.push("observed", up(&observed));
}

/// The GP regression of E.3–E.4 on arbitrary per-cell data: `data[i]` is the observation `(y, σ²)`
/// of evidence cell `i` of `geometry` (`None`: no training point there), `params` the kernel, ℓ (in
/// cells), `s_f²` and μ₀ (`n_tiles` is set per dispatch), local maps of `tile × tile` cores with
/// `margin` cells of training points around them. Returns the posterior mean and variance of every
/// cell (test points are all core cells, training cells included) and the work done — the same tile
/// rows and kernel dispatch (CPU `kernels_ref::grf_update`, GPU `crate::gpu::grf`) as [`grf`].
pub fn grf_field(
    geometry: &GridGeometry,
    data: &[Option<(f64, f64)>],
    params: GrfParams,
    tile: u32,
    margin: u32,
    backend: Backend,
) -> Result<(Vec<f32>, Vec<f32>, GrfReport)> {
    if data.len() != geometry.len() || tile == 0 {
        return Err(Error::Param(format!(
            "grf_field: {} data for {} cells, tile {tile}",
            data.len(),
            geometry.len()
        )));
    }
    let mut rep = field_report(params, tile, margin);
    let (mean, var) = predict_tiles(
        geometry,
        data,
        params,
        &field_plan(tile, margin, backend),
        &mut rep,
        &indicatif::ProgressBar::hidden(),
        true,
    )?;
    Ok((mean, var, rep))
}

/// The report [`grf_field`] starts from: its plan, no work yet.
pub fn field_report(params: GrfParams, tile: u32, margin: u32) -> GrfReport {
    GrfReport {
        margin_cells: margin,
        ell_cells: params.ell as f64,
        sf2: params.sf2 as f64,
        refine: 1,
        tile,
        ..GrfReport::default()
    }
}

fn field_plan(tile: u32, margin: u32, backend: Backend) -> TilePlan {
    TilePlan {
        tile,
        rho: 1,
        margin,
        backend,
        solver: GrfSolver::Recursive,
    }
}

/// The rows [`grf_field_rows`] needs the observations of to predict `rows` of `geometry`: the
/// rows of the local maps that reach into `rows` (their tile rows count from row 0), with `margin`
/// rows around them, clipped to the grid.
pub fn field_window(geometry: &GridGeometry, rows: RowBand, tile: u32, margin: u32) -> RowBand {
    let lo = (rows.row0 / tile * tile).saturating_sub(margin);
    let hi = ((rows.row0 + rows.rows).div_ceil(tile) * tile + margin).min(geometry.height);
    RowBand {
        row0: lo,
        rows: hi - lo,
    }
}

/// [`grf_field`] on the rows `rows` of `geometry` only, from the observations of the rows `window`
/// (`data`, row-major from `window.row0`; at least [`field_window`] of `rows`): the local maps
/// that reach into `rows`, each exactly as the whole-grid call computes it, so their values are
/// the same bits. Returns the mean and variance of the cells of `rows`; the report counts the work
/// of the local maps whose tile row starts in `rows` only, so that the reports of a grid's bands
/// add up to the whole grid's (a tile row across two bands is computed by both).
#[expect(
    clippy::too_many_arguments,
    reason = "grf_field's arguments and the two row ranges"
)]
pub fn grf_field_rows(
    geometry: &GridGeometry,
    data: &[Option<(f64, f64)>],
    window: RowBand,
    rows: RowBand,
    params: GrfParams,
    tile: u32,
    margin: u32,
    backend: Backend,
) -> Result<(Vec<f32>, Vec<f32>, GrfReport)> {
    let w = geometry.width as usize;
    let need = field_window(geometry, rows, tile.max(1), margin);
    let covers = window.row0 <= need.row0 && need.row0 + need.rows <= window.row0 + window.rows;
    if tile == 0 || data.len() != window.rows as usize * w || !covers {
        return Err(Error::Param(format!(
            "grf_field_rows: {} data for rows {window:?} of width {w}, rows {rows:?} need \
             {need:?}, tile {tile}",
            data.len()
        )));
    }
    let mut rep = field_report(params, tile, margin);
    let plan = field_plan(tile, margin, backend);
    let n = rows.rows as usize * w;
    let (mut mean, mut var) = (vec![0.0f32; n], vec![0.0f32; n]);
    let end = rows.row0 + rows.rows;
    for tr in rows.row0 / tile..end.div_ceil(tile) {
        let owned = (rows.row0..end).contains(&(tr * tile));
        let mut shared = GrfReport::default();
        let r = if owned { &mut rep } else { &mut shared };
        let (batch, m, v) =
            solve_tile_row(geometry, data, window.row0, tr, params, &plan, true, r)?;
        for (t, &(c0, r0, cw, ch)) in batch.tiles.iter().zip(&batch.cores) {
            let first = (t.point0 + t.n_train) as usize;
            for k in 0..(cw * ch) as usize {
                let r = r0 + (k / cw as usize) as u32;
                if (rows.row0..end).contains(&r) {
                    let ix = (r - rows.row0) as usize * w + c0 as usize + k % cw as usize;
                    mean[ix] = m[first + k];
                    var[ix] = v[first + k];
                }
            }
        }
    }
    Ok((mean, var, rep))
}

/// How the local maps of one GRF pass are laid out and solved.
#[derive(Clone, Copy)]
pub(crate) struct TilePlan {
    /// Core side, evidence cells.
    pub(crate) tile: u32,
    /// Test points per evidence cell side.
    pub(crate) rho: u32,
    /// Training margin, evidence cells.
    pub(crate) margin: u32,
    /// Where the local maps run.
    pub(crate) backend: Backend,
    /// The CPU's local-map solver (the GPU runs the recursion).
    pub(crate) solver: GrfSolver,
}

/// Every tile row of `g` through the local-map solver of `plan`: posterior mean and variance on
/// the grid refined `plan.rho` times (row-major, `g.width·ρ` query cells a row); `rep` counts the
/// work. `variance: false` lets the CPU's Cholesky solvers skip the variances (most of their flops:
/// `grf_envelope::posterior_envelope`); the variances returned are then not the posterior's.
pub(crate) fn predict_tiles(
    g: &GridGeometry,
    data: &[Option<(f64, f64)>],
    params: GrfParams,
    plan: &TilePlan,
    rep: &mut GrfReport,
    progress: &indicatif::ProgressBar,
    variance: bool,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (t, rho) = (plan.tile, plan.rho);
    let qw = g.width as usize * rho as usize;
    let q_len = qw * g.height as usize * rho as usize;
    let mut mean_q = vec![0.0f32; q_len];
    let mut var_q = vec![0.0f32; q_len];
    let tile_rows = g.height.div_ceil(t);
    progress.set_length(tile_rows as u64);
    for tr in 0..tile_rows {
        let (batch, mean, var) = solve_tile_row(g, data, 0, tr, params, plan, variance, rep)?;
        // Scatter the test points (core cells × ρ², row-major over the core's query cells).
        for (tile, &(c0, r0, cw, ch)) in batch.tiles.iter().zip(&batch.cores) {
            let first = (tile.point0 + tile.n_train) as usize;
            let cqw = (cw * rho) as usize;
            for (k, (m, v)) in mean[first..first + (cw * ch * rho * rho) as usize]
                .iter()
                .zip(&var[first..])
                .enumerate()
            {
                let (qr, qc) = (k / cqw, k % cqw);
                let ix = (r0 * rho) as usize * qw + qr * qw + (c0 * rho) as usize + qc;
                mean_q[ix] = *m;
                var_q[ix] = *v;
            }
        }
        progress.inc(1);
    }
    Ok((mean_q, var_q))
}

/// E.5's default signal variance `max(1, var(y))` over the training values (population variance).
pub fn default_sf2(values: impl Iterator<Item = f64>) -> f64 {
    let vals: Vec<f64> = values.collect();
    let mean = vals.iter().sum::<f64>() / vals.len().max(1) as f64;
    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len().max(1) as f64;
    var.max(1.0)
}

/// What every tile row needs: the observations, the kernel parameters, margin and tile side.
struct Prepared {
    /// Per evidence cell: `(y, σ²)` of its observation, `None` where unobserved.
    data: Vec<Option<(f64, f64)>>,
    params: GrfParams,
    margin: u32,
    tile: u32,
    rep: GrfReport,
}

fn prepare(counts: &Counts, ogm: &OgmParams, cfg: &GrfConfig) -> Result<Prepared> {
    cfg.validate()?;
    let g = counts.geometry;
    let (y, n) = observations(counts, ogm);
    let data: Vec<Option<(f64, f64)>> = y
        .iter()
        .zip(&n)
        .map(|(&y, &n)| match (n, cfg.noise) {
            (0, _) => None,
            (_, NoiseModel::Summed) => Some((y, cfg.sigma2)),
            (n, NoiseModel::Averaged) => Some((y / n as f64, cfg.sigma2 / n as f64)),
        })
        .collect();
    let sf2 = cfg
        .sf2
        .unwrap_or_else(|| default_sf2(data.iter().flatten().map(|d| d.0)));
    let margin = cfg.margin_cells(g.resolution);
    let ell = cfg.ell_cells(g.resolution);
    let params = GrfParams {
        n_tiles: 0,
        kernel: cfg.kernel.code(),
        ell: ell as f32,
        sf2: sf2 as f32,
        mu0: cfg.mu0 as f32,
        ..GrfParams::default()
    };
    let observed_fraction = n.iter().filter(|&&n| n > 0).count() as f64 / n.len().max(1) as f64;
    let tile = cfg
        .tile
        .unwrap_or_else(|| auto_tile(observed_fraction, margin, cfg.refine));
    let rep = GrfReport {
        margin_cells: margin,
        ell_cells: ell,
        sf2,
        refine: cfg.refine,
        tile,
        ..GrfReport::default()
    };
    Ok(Prepared {
        data,
        params,
        margin,
        tile,
        rep,
    })
}

/// The `grf_update` inputs of real local maps, for benchmarks: `min_tiles` local maps with
/// training points (fewer if the map has fewer), from the tile rows of `grf` on `counts`.
pub struct LocalMaps {
    /// Kernel parameters (`n_tiles` set).
    pub params: GrfParams,
    /// The local maps.
    pub tiles: Vec<GrfTile>,
    /// Their points (training, then test).
    pub points: Vec<[f32; 2]>,
    /// Their observations `(y, σ²)`.
    pub obs: Vec<[f32; 2]>,
    /// Tile side, margin, element updates and flops of the batch (as in [`GrfReport`]).
    pub report: GrfReport,
}

/// See [`LocalMaps`]. Tile rows are taken from the middle of the map, where the data are.
pub fn local_maps(
    counts: &Counts,
    ogm: &OgmParams,
    cfg: &GrfConfig,
    min_tiles: usize,
) -> Result<LocalMaps> {
    let Prepared {
        data,
        params,
        margin,
        tile,
        mut rep,
        ..
    } = prepare(counts, ogm, cfg)?;
    let g = counts.geometry;
    let rows = g.height.div_ceil(tile);
    let mut out = LocalMaps {
        params,
        tiles: Vec::new(),
        points: Vec::new(),
        obs: Vec::new(),
        report: GrfReport::default(),
    };
    for tr in (rows / 3..rows).chain(0..rows / 3) {
        let b = tile_row(&g, &data, 0, (tile, cfg.refine), tr, margin, &mut rep);
        for t in b.tiles.iter().filter(|t| t.n_train > 0) {
            if out.tiles.len() >= min_tiles {
                break;
            }
            let base = out.points.len() as u32;
            let range = t.point0 as usize..(t.point0 + t.n_points) as usize;
            out.points.extend_from_slice(&b.points[range.clone()]);
            out.obs.extend_from_slice(&b.obs[range]);
            out.tiles.push(GrfTile { point0: base, ..*t });
        }
        if out.tiles.len() >= min_tiles {
            break;
        }
    }
    // Count exactly the batch's work.
    rep.tiles = out.tiles.len();
    rep.observations = out.tiles.iter().map(|t| t.n_train as u64).sum();
    (rep.element_updates, rep.flops) = out.tiles.iter().fold((0.0, 0.0), |(e, f), t| {
        let (m, n) = (t.n_train as f64, t.n_points as f64);
        (
            e + m * (m - 1.0) / 2.0 * n,
            f + m * (m - 1.0) * n + 4.0 * m * n,
        )
    });
    out.params.n_tiles = out.tiles.len() as u32;
    out.report = rep;
    Ok(out)
}

pub(crate) fn too_big() -> Error {
    Error::Grid("the refined query grid is larger than 2³² cells a side".into())
}

/// Tile row `tr` of `g` (`plan`'s local maps) through the update kernel: the batch and the
/// posterior mean and variance of its points. `data` holds the rows from `data_row0` on.
#[expect(
    clippy::too_many_arguments,
    reason = "the tile row, its data and the plan"
)]
fn solve_tile_row(
    g: &GridGeometry,
    data: &[Option<(f64, f64)>],
    data_row0: u32,
    tr: u32,
    params: GrfParams,
    plan: &TilePlan,
    variance: bool,
    rep: &mut GrfReport,
) -> Result<(TileBatch, Vec<f32>, Vec<f32>)> {
    let (t, rho) = (plan.tile, plan.rho);
    let batch = tile_row(g, data, data_row0, (t, rho), tr, plan.margin, rep);
    let mut mean = vec![0.0f32; batch.points.len()];
    let mut var = vec![0.0f32; batch.points.len()];
    let p = GrfParams {
        n_tiles: batch.tiles.len() as u32,
        ..params
    };
    let clock = std::time::Instant::now();
    match (plan.backend, plan.solver) {
        (Backend::Cpu, GrfSolver::Recursive) => kernels_ref::grf_update(
            &p,
            &batch.tiles,
            &batch.points,
            &batch.obs,
            &mut mean,
            &mut var,
        ),
        (Backend::Cpu, GrfSolver::Cholesky) => grf_update_cholesky(
            &p,
            &batch.tiles,
            &batch.points,
            &batch.obs,
            &mut mean,
            &mut var,
            Some(rho),
            Layout::Auto,
            variance,
        ),
        (Backend::Gpu(gpu), _) => crate::gpu::grf::grf_update_gpu(
            gpu,
            &p,
            &batch.tiles,
            &batch.points,
            &batch.obs,
            &mut mean,
            &mut var,
        )?,
    }
    rep.kernel_s += clock.elapsed().as_secs_f64();
    Ok((batch, mean, var))
}

/// Build the local maps of tile row `tr` (`data` holds the rows from `data_row0` on).
fn tile_row(
    g: &GridGeometry,
    data: &[Option<(f64, f64)>],
    data_row0: u32,
    (t, rho): (u32, u32),
    tr: u32,
    margin: u32,
    rep: &mut GrfReport,
) -> TileBatch {
    let mut b = TileBatch {
        tiles: Vec::new(),
        points: Vec::new(),
        obs: Vec::new(),
        cores: Vec::new(),
    };
    let r0 = tr * t;
    let ch = t.min(g.height - r0);
    for c0 in (0..g.width).step_by(t as usize) {
        let cw = t.min(g.width - c0);
        // Training points: observed cells of the dilated core, nearest the core's centre first.
        let (rlo, rhi) = (r0.saturating_sub(margin), (r0 + ch + margin).min(g.height));
        let (clo, chi) = (c0.saturating_sub(margin), (c0 + cw + margin).min(g.width));
        let (cx, cy) = (cw as f32 / 2.0, ch as f32 / 2.0);
        let mut train: Vec<([f32; 2], [f32; 2])> = Vec::new();
        for r in rlo..rhi {
            for c in clo..chi {
                if let Some((y, s2)) = data[((r - data_row0) * g.width + c) as usize] {
                    let s = [c as f32 - c0 as f32 + 0.5, r as f32 - r0 as f32 + 0.5];
                    train.push((s, [y as f32, s2 as f32]));
                }
            }
        }
        if train.len() > MAX_TRAIN as usize {
            let d = |s: &[f32; 2]| (s[0] - cx).powi(2) + (s[1] - cy).powi(2);
            train.sort_by(|a, b| d(&a.0).total_cmp(&d(&b.0)));
            train.truncate(MAX_TRAIN as usize);
            rep.tiles_truncated += 1;
        }
        let point0 = b.points.len() as u32;
        let m = train.len() as u32;
        for (s, o) in &train {
            b.points.push(*s);
            b.obs.push(*o);
        }
        // Test points: the core's query cells, row-major, at their centres.
        for qr in 0..ch * rho {
            for qc in 0..cw * rho {
                b.points.push([
                    (qc as f32 + 0.5) / rho as f32,
                    (qr as f32 + 0.5) / rho as f32,
                ]);
                b.obs.push([0.0, 0.0]);
            }
        }
        let n = b.points.len() as u32 - point0;
        b.tiles.push(GrfTile {
            point0,
            n_train: m,
            n_points: n,
            scratch0: 0,
        });
        b.cores.push((c0, r0, cw, ch));
        rep.tiles += 1;
        rep.observations += m as u64;
        let (m, n) = (m as f64, n as f64);
        rep.element_updates += m * (m - 1.0) / 2.0 * n;
        rep.flops += m * (m - 1.0) * n + 4.0 * m * n;
    }
    b
}

/// The standard (batch) GP posterior of E.2 at `test` given `train` observations `(y, σ²)`, by a
/// dense Cholesky factorisation (faer): the oracle of the recursion. `O(M³)`.
pub fn batch_posterior(
    p: &GrfParams,
    train: &[[f32; 2]],
    obs: &[[f32; 2]],
    test: &[[f32; 2]],
) -> Result<(Vec<f64>, Vec<f64>)> {
    use kernels_ref::grf_update::grf_covariance;
    let (m, t) = (train.len(), test.len());
    let mu0 = p.mu0 as f64;
    if m == 0 {
        return Ok((
            vec![mu0; t],
            test.iter().map(|&s| grf_covariance(p, s, s)).collect(),
        ));
    }
    let k = Mat::<f64>::from_fn(m, m, |i, j| {
        grf_covariance(p, train[i], train[j]) + if i == j { obs[i][1] as f64 } else { 0.0 }
    });
    let llt = k
        .llt(Side::Lower)
        .map_err(|e| Error::Param(format!("batch GP: K + Σ is not positive definite ({e:?})")))?;
    let ks = Mat::<f64>::from_fn(m, t, |i, j| grf_covariance(p, train[i], test[j]));
    let resid = Mat::<f64>::from_fn(m, 1, |i, _| obs[i][0] as f64 - mu0);
    let alpha = llt.solve(&resid);
    let w = llt.solve(&ks);
    let mean = (0..t)
        .map(|j| mu0 + (0..m).map(|i| ks[(i, j)] * alpha[(i, 0)]).sum::<f64>())
        .collect();
    let var = (0..t)
        .map(|j| {
            grf_covariance(p, test[j], test[j])
                - (0..m).map(|i| ks[(i, j)] * w[(i, j)]).sum::<f64>()
        })
        .collect();
    Ok((mean, var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::grf_update::grf_update_main;

    #[test]
    fn auto_tile_picks_the_cost_minimum_without_truncating_local_maps() {
        // Intel-like (37 % observed), default margin 9: 8 at ρ = 1, 4 at ρ = 5.
        assert_eq!(auto_tile(0.37, 9, 1), 8);
        assert_eq!(auto_tile(0.37, 9, 5), 4);
        // A densely observed map must not get tiles whose regions pass MAX_TRAIN points.
        for f in [0.5, 0.85, 1.0] {
            let t = auto_tile(f, 9, 1);
            assert!((t + 18).pow(2) <= MAX_TRAIN, "f {f}: tile {t}");
        }
        // A margin wider than MAX_TRAIN allows: large cores, not 2 × 2 ones that would each
        // condition on 1536 points.
        assert!(auto_tile(0.85, 21, 1) >= 32);
    }

    #[test]
    fn auto_tile_cholesky_shares_the_margin_over_larger_cores() {
        // The calibrated grf on the real logs: margin 10, Wendland support 6 cells, ~40 % observed:
        // 16 (the recursion's model says 8); the same at ρ = 5 (the factor does not depend on ρ).
        assert_eq!(auto_tile_cholesky(0.4, 10, 1, Some(6.0)), 16);
        assert_eq!(auto_tile(0.4, 10, 1), 8);
        // Never past MAX_TRAIN when a side fits, for compact and dense kernels alike.
        for f in [0.2, 0.5, 0.85, 1.0] {
            for support in [Some(3.0), Some(9.0), None] {
                let t = auto_tile_cholesky(f, 9, 1, support);
                assert!((t + 18).pow(2) <= MAX_TRAIN, "f {f}, {support:?}: tile {t}");
            }
        }
        // The factor's cost per query cell falls until T ≈ 2·margin: a narrow margin takes a
        // smaller core than a wide one.
        assert!(
            auto_tile_cholesky(0.4, 2, 1, Some(2.0)) <= auto_tile_cholesky(0.4, 10, 1, Some(6.0))
        );
    }
    use kernels_ref::rng::SplitMix64;

    /// A random local map: `m` training points with observations, `t` test points, in a 12-cell box.
    pub(crate) fn random_tile(m: usize, t: usize, seed: u64) -> (Vec<[f32; 2]>, Vec<[f32; 2]>) {
        let mut rng = SplitMix64::new(seed);
        let mut pts = Vec::new();
        let mut obs = Vec::new();
        for i in 0..m + t {
            pts.push([rng.range(0.0, 12.0) as f32, rng.range(0.0, 12.0) as f32]);
            obs.push(if i < m {
                [rng.range(-4.0, 4.0) as f32, rng.range(0.2, 2.0) as f32]
            } else {
                [0.0, 0.0]
            });
        }
        (pts, obs)
    }

    #[test]
    fn recursion_equals_the_batch_posterior() {
        for (kernel, ell) in [
            (grf_kernel::SE, 2.0),
            (grf_kernel::OU, 3.0),
            (grf_kernel::TENSOR_TRIANGLE, 4.0),
            (grf_kernel::WENDLAND, 5.0),
        ] {
            for (m, t, seed) in [
                (0, 5, 1),
                (1, 3, 2),
                (37, 50, 3),
                (150, 77, 4),
                (400, 300, 5),
            ] {
                let p = GrfParams {
                    n_tiles: 1,
                    kernel,
                    ell,
                    sf2: 2.5,
                    mu0: -0.5,
                    ..GrfParams::default()
                };
                let (pts, obs) = random_tile(m, t, seed);
                let tile = GrfTile {
                    point0: 0,
                    n_train: m as u32,
                    n_points: (m + t) as u32,
                    scratch0: 0,
                };
                let (mr, vr) = grf_update_main(&p, &tile, &pts, &obs);
                let (mb, vb) = batch_posterior(&p, &pts[..m], &obs[..m], &pts[m..]).unwrap();
                for j in 0..t {
                    let em = (mr[j] - mb[j]).abs() / (1.0 + mb[j].abs());
                    let ev = (vr[j] - vb[j]).abs() / 2.5;
                    assert!(
                        em < 1e-9 && ev < 1e-9,
                        "kernel {kernel}, M={m}: test point {j}: mean {} vs {}, var {} vs {}",
                        mr[j],
                        mb[j],
                        vr[j],
                        vb[j]
                    );
                }
            }
        }
    }

    #[test]
    fn query_refinement_must_divide_the_resolution() {
        assert_eq!(refine_for(0.05, None).unwrap(), 1);
        assert_eq!(refine_for(0.05, Some(0.01)).unwrap(), 5);
        assert_eq!(refine_for(0.05, Some(0.05)).unwrap(), 1);
        assert!(refine_for(0.05, Some(0.03)).is_err());
        assert!(refine_for(0.05, Some(0.1)).is_err());
        assert!(refine_for(0.05, Some(-1.0)).is_err());
    }
}
