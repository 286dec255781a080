//! The calibrated `grf` on row tiles (issue 17): a Schwarz-style iteration without a coarse level.
//!
//! Each Newton step of the calibrated `grf` ([`super::grf_laplace`]) is one regression on the local
//! maps, and a local map's result depends on the pseudo-observations within its core plus the
//! training margin: the mode couples cells only through chains of local maps, and its dependence
//! on far data decays geometrically (the module docs of [`super::grf`] measure the decay per
//! margin). So a tile can solve its rows with everything farther away frozen:
//! - the **regression window** is the tile's rows plus `overlap` rows each side (the *solve*
//!   rows, which Newton moves) plus the training margin, widened to whole local-map cores of the
//!   whole grid (cores start at multiples of the core side `T` from row 0, so every core the tile
//!   computes is the whole grid's core with the same training points);
//! - the rows of the window outside the solve rows keep the round's iterate, and so their
//!   pseudo-observations;
//! - one round: every tile runs Newton on its solve rows from the round's iterate and keeps its
//!   own rows; stop when a round moved no cell by more than `tol`.
//!
//! At the fixed point every core's regression reproduces the iterate, in every tile as in the whole
//! grid, so the iteration's limit is the whole-grid mode. No coarse step: unlike the MRF, the
//! compact-support GP does not carry evidence across unobserved regions (far from data its mean
//! returns to μ₀ within the kernel's support), so nothing long-range is left for one.
//!
//! The final layers: one regression with variances at the converged iterate on each tile's
//! window, its own rows kept — the whole grid's last regression, core for core.

use super::beam_model::{BeamCounts, occupancy};
use super::grf::{GrfReport, TilePlan, push_evidence_layers};
use super::grf_laplace::Setup as GrfSetup;
use super::grf_laplace::{NewtonScope, newton_grf_scoped};
use super::mrf::push_beam_probability;
use super::schwarz::rows_of;
use crate::error::Result;
use crate::evidence::Counts;
use crate::grid::{GridGeometry, LayerSet, RowBand};

/// Newton step tolerance of a tile's solve (log odds): well below the rounds' tolerance.
pub const LOCAL_STEP_TOL: f64 = 1e-6;

/// Most Newton steps of a tile's solve.
pub const LOCAL_MAX_STEPS: usize = 30;

/// A tile's rows: its own, the rows its Newton moves, and the regression window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrfWindows {
    /// The tile's own rows.
    pub interior: RowBand,
    /// The rows Newton moves (`overlap` more each side, within the grid).
    pub solve: RowBand,
    /// The regression window: `solve` plus the margin, widened to whole cores of side `tile`.
    pub regress: RowBand,
}

/// The windows of tile `interior` on a grid of `height` rows.
pub fn windows(height: u32, interior: RowBand, overlap: u32, tile: u32, margin: u32) -> GrfWindows {
    let lo = interior.row0.saturating_sub(overlap);
    let hi = (interior.row0 + interior.rows + overlap).min(height);
    let solve = RowBand {
        row0: lo,
        rows: hi - lo,
    };
    let t = tile.max(1);
    let rlo = lo.saturating_sub(margin) / t * t;
    let rhi = (hi + margin).div_ceil(t).saturating_mul(t).min(height);
    GrfWindows {
        interior,
        solve,
        regress: RowBand {
            row0: rlo,
            rows: rhi - rlo,
        },
    }
}

/// What a tile needs of the whole grid's calibrated `grf` (fixed by `fieldmap plan`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GrfFitted {
    /// The covariance function.
    pub kernel: super::grf::GrfKernel,
    /// ℓ, evidence cells (as the local maps hold it, f32).
    pub ell_cells: f32,
    /// `s_f²` (f32).
    pub sf2: f32,
    /// μ₀, log odds.
    pub mu0: f64,
    /// Registration spread σ, metres.
    pub reg_sigma: f64,
    /// The sensor rates of the likelihood.
    pub rates: super::beam_model::SensorRates,
    /// Core side of the local maps, cells.
    pub tile: u32,
    /// Training margin, cells.
    pub margin: u32,
    /// The CPU's local-map solver.
    pub solver: super::grf_solve::GrfSolver,
}

impl GrfFitted {
    /// The values of a whole-grid run's setup.
    pub(crate) fn of(setup: &GrfSetup, kernel: super::grf::GrfKernel, reg_sigma: f64) -> Self {
        GrfFitted {
            kernel,
            ell_cells: setup.params.ell,
            sf2: setup.params.sf2,
            mu0: setup.mu0,
            reg_sigma,
            rates: setup.rates,
            tile: setup.plan.tile,
            margin: setup.plan.margin,
            solver: setup.plan.solver,
        }
    }

    /// The setup every tile runs (on `backend`).
    pub(crate) fn setup(&self, backend: crate::evidence::Backend) -> GrfSetup {
        GrfSetup {
            params: kernels_ref::types::GrfParams {
                n_tiles: 0,
                kernel: self.kernel.code(),
                ell: self.ell_cells,
                sf2: self.sf2,
                mu0: self.mu0 as f32,
                ..kernels_ref::types::GrfParams::default()
            },
            plan: TilePlan {
                tile: self.tile,
                rho: 1,
                margin: self.margin,
                backend,
                solver: self.solver,
            },
            mu0: self.mu0,
            rates: self.rates,
        }
    }
}

fn range_in(outer: RowBand, inner: RowBand, width: u32) -> std::ops::Range<usize> {
    let w = width as usize;
    let k0 = (inner.row0 - outer.row0) as usize * w;
    k0..k0 + inner.rows as usize * w
}

/// One tile's round: Newton on its solve rows from the iterate `x` (its regression window), with
/// `beams` the registered counts of that window. Returns the tile's own rows and their largest
/// change.
pub(crate) fn tile_round(
    geometry: &GridGeometry,
    win: &GrfWindows,
    beams: &BeamCounts,
    x: &[f64],
    setup: &GrfSetup,
) -> Result<(Vec<f64>, f64, usize)> {
    let w = geometry.width;
    let scope = NewtonScope {
        max_steps: LOCAL_MAX_STEPS,
        step_tol: LOCAL_STEP_TOL,
        free: Some(range_in(win.regress, win.solve, w)),
    };
    let mut rep = GrfReport::default();
    let mode = newton_grf_scoped(beams, setup, Some(x), &mut rep, "grf tile", &scope)?;
    let own = range_in(win.regress, win.interior, w);
    let z = mode.mean[own.clone()].to_vec();
    let change = z
        .iter()
        .zip(&x[own])
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    Ok((z, change, mode.report.steps))
}

/// The tile's layers at the converged iterate `x` (its regression window): the whole grid's last
/// regression (with variances) on its cores, its own rows kept. `counts`: the tile's own rows'
/// counts; `theta`: the occupancy threshold.
pub(crate) fn tile_layers(
    geometry: &GridGeometry,
    win: &GrfWindows,
    counts: &Counts,
    beams: &BeamCounts,
    x: &[f64],
    setup: &GrfSetup,
    theta: f64,
) -> Result<LayerSet> {
    let w = geometry.width;
    let g = beams.geometry;
    let (data, _) = super::grf_laplace::pseudo(beams, &setup.rates, x);
    let mut rep = GrfReport::default();
    let bar = indicatif::ProgressBar::hidden();
    let (_, var) =
        super::grf::predict_tiles(&g, &data, setup.params, &setup.plan, &mut rep, &bar, true)?;
    let own = range_in(win.regress, win.interior, w);
    let m64 = rows_of(x, w, win.regress, win.interior).to_vec();
    let v64: Vec<f64> = var[own].iter().map(|&v| v as f64).collect();
    let mut set = LayerSet::new(counts.geometry);
    set.push(
        "probability",
        m64.iter()
            .zip(&v64)
            .map(|(&m, &v)| occupancy(m, v, theta) as f32)
            .collect(),
    );
    set.push("logodds", m64.iter().map(|&v| v as f32).collect());
    set.push("variance", v64.iter().map(|&v| v as f32).collect());
    push_beam_probability(&mut set, &m64, &v64, &setup.rates);
    push_evidence_layers(&mut set, counts, 1);
    Ok(set)
}
