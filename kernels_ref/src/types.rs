//! `#[repr(C)]` structs shared with WGSL. Each must be kept in sync with its twin in
//! `shaders/shared/*.wgsl`; a test in `tests/shaders.rs` checks the sizes naga reflects.

use bytemuck::{Pod, Zeroable};

/// A stand-in for +∞ in beam records: WGSL has no infinity literal and some drivers flush
/// infinities under fast-math, so "never" is a large finite value no real `t` can reach.
pub const T_FAR: f32 = 3.0e38;

/// One beam prepared for exact grid traversal (Amanatides–Woo), in grid cell coordinates.
///
/// Keep in sync with `struct Beam` in `shaders/shared/beam.wgsl`.
///
/// The host computes the first boundary crossings and the per-cell increments in f64 and rounds them
/// to f32 once; the traversal then only *adds* f32 values and *compares* them. WGSL and Vulkan require
/// f32 addition to be correctly rounded and there is no multiply to fuse, so the GPU and this
/// reference visit exactly the same cells and classify them the same way: counts agree bit for bit.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Beam {
    /// Column of the start cell (may lie outside the grid).
    pub cell_x: i32,
    /// Row of the start cell (may lie outside the grid).
    pub cell_y: i32,
    /// −1 or +1: the column step when crossing a vertical boundary.
    pub step_x: i32,
    /// −1 or +1: the row step when crossing a horizontal boundary.
    pub step_y: i32,
    /// Distance along the beam (m) to the first vertical boundary, or [`T_FAR`].
    pub t_max_x: f32,
    /// Distance along the beam (m) to the first horizontal boundary, or [`T_FAR`].
    pub t_max_y: f32,
    /// Distance along the beam between vertical boundaries (`r/|cos|`), 0 if never crossed.
    pub t_delta_x: f32,
    /// Distance along the beam between horizontal boundaries (`r/|sin|`), 0 if never crossed.
    pub t_delta_y: f32,
    /// Length of the traversed segment (m): `min(z + α/2, z_max)` for a hit, the free length otherwise.
    pub t_end: f32,
    /// `2z − α`: a cell whose entry + exit distances exceed this has its mid-parameter within α/2 of
    /// the reading, so it is a *hit* (docs/methods.md A.3–A.4); [`T_FAR`] for beams with no return.
    pub t_hit2: f32,
    /// Upper bound on the cells visited (`|Δcol| + |Δrow| + 2`): a guard against any float surprise.
    pub n_cells: u32,
    /// Lowest row the beam can touch, so a tile can skip beams that miss it.
    pub row_min: i32,
    /// Highest row the beam can touch.
    pub row_max: i32,
}

/// Per-dispatch parameters of `beam_evidence`. Keep in sync with `struct EvidenceParams` in
/// `shaders/beam_evidence.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct EvidenceParams {
    /// Grid width in cells.
    pub width: u32,
    /// First row of the tile (row band) whose counters are bound.
    pub row0: u32,
    /// Rows in the tile.
    pub rows: u32,
    /// Beams in the beam buffer.
    pub n_beams: u32,
}

/// Per-dispatch parameters of the MRF stencil kernels (`mrf_sweep`, `mrf_residual`, `mrf_apply`).
/// Keep in sync with `struct MrfParams` in `shaders/shared/mrf.wgsl`.
///
/// The system is `H x = b` with `H = diag(d) + c·L_w` (docs/methods.md §C–§D, `c = 2β`), `L_w` the
/// weighted graph Laplacian of the grid with free boundary: axial pairs weigh 1, diagonal pairs
/// `w_diag` (0 for a first-order neighbourhood).
///
/// Layout of a tile (row band): `d`, `b`, `r` hold `rows × width` values of the band's own rows;
/// `x` (and `p` of `mrf_apply`) hold `(rows + 2) × width` values: one halo row above and below, so
/// band-local row `k` of the band is stored at `(k + 1)·width`. Halo rows outside the grid are never read.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct MrfParams {
    /// Grid width (cells).
    pub width: u32,
    /// Grid height (all bands).
    pub height: u32,
    /// First grid row of this band.
    pub row0: u32,
    /// Rows of this band.
    pub rows: u32,
    /// Colour updated by `mrf_sweep`: cells with `(col mod 2) + 2·(row mod 2) == colour`. Cells of one
    /// colour are never neighbours, even diagonally, so a colour can be updated in parallel.
    pub colour: u32,
    /// SOR relaxation factor ω (1 = Gauss–Seidel).
    pub omega: f32,
    /// Coupling `c = 2β`.
    pub coupling: f32,
    /// Weight of diagonal pairs (0: first-order neighbourhood).
    pub w_diag: f32,
}

/// Covariance functions of the GRF method (docs/methods.md E.1), `d` in cells, `ℓ` in cells.
/// The codes are shared with `shaders/shared/grf.wgsl`.
pub mod grf_kernel {
    /// Squared exponential `s_f² exp(−d²/(2ℓ²))` (default).
    pub const SE: u32 = 0;
    /// Ornstein–Uhlenbeck `s_f² exp(−d/ℓ)`.
    pub const OU: u32 = 1;
    /// Triangle of the Euclidean distance `s_f² (1 − d/ℓ)₊`: positive definite in 1-D only.
    pub const TRIANGLE: u32 = 2;
    /// Tensor-product triangle `s_f² (1 − |dx|/ℓ)₊ (1 − |dy|/ℓ)₊`: compact and valid in 2-D.
    pub const TENSOR_TRIANGLE: u32 = 3;
    /// Wendland `s_f² (1 − d/ℓ)₊⁴ (4d/ℓ + 1)`: compact and valid in 2-D (and 3-D).
    pub const WENDLAND: u32 = 4;
}

/// Per-dispatch parameters of `grf_update`. Keep in sync with `struct GrfParams` in
/// `shaders/shared/grf.wgsl` (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GrfParams {
    /// Local maps (tiles) in this dispatch.
    pub n_tiles: u32,
    /// Covariance function, one of [`grf_kernel`].
    pub kernel: u32,
    /// Length-scale ℓ, in evidence cells.
    pub ell: f32,
    /// Signal variance `s_f²`.
    pub sf2: f32,
    /// Prior mean μ₀ (log odds).
    pub mu0: f32,
    /// First observation step of this dispatch (the GPU splits the recursion into chunks of steps;
    /// the CPU reference runs all steps and ignores `k0`/`k1`).
    pub k0: u32,
    /// One past the last observation step of this dispatch.
    pub k1: u32,
    /// Padding.
    pub pad: u32,
}

/// One local map of `grf_update`. Keep in sync with `struct GrfTile` in `shaders/shared/grf.wgsl`
/// (16 bytes).
///
/// The tile's points are `points[point0 .. point0 + n_points]`: first its `n_train` training points
/// (observed cells; their observations are `obs[point0 ..]`), then its test points (where the map is
/// queried). The recursion's working rows live in `scratch[scratch0 .. scratch0 + n_train·n_points]`;
/// test point `t` writes `mean[point0 + n_train + t]`, `var[...]` (the training slots are unused).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GrfTile {
    /// First point (and observation) of the tile.
    pub point0: u32,
    /// Training points (observations), first in the tile's points.
    pub n_train: u32,
    /// All points: training then test.
    pub n_points: u32,
    /// First scratch value of the tile.
    pub scratch0: u32,
}

/// Evidence codes of the dynamic maps: one byte per cell and step, 4 per `u32` word, time-major —
/// the code of cell `i` at step `t` is bits `8·(i % 4) ..` of word `t·words_per_step + i / 4`, so
/// the invocations of neighbouring cells read neighbouring words.
///
/// A code is the step's log-likelihood ratio `ℓ = ln p(counts | occupied) − ln p(counts | free)`
/// of the cell's hit and miss counts under the count emission (`src/methods/dynamic/emission.rs`),
/// quantised to `1/SCALE` nat as a two's-complement `i8` (±15.9 nat; a step stronger than that
/// saturates, which moves a posterior by less than the transition clamp `ε_p` allows). Code 0
/// (`ℓ = 0`) is "no evidence": a step without beams, or one whose evidence rounds to nothing —
/// both state-independent, so the HMM skips them in closed form.
pub mod hmm_code {
    /// Not observed (or no evidence either way): `ℓ = 0`.
    pub const NONE: u32 = 0;
    /// Bits per code.
    pub const BITS: u32 = 8;
    /// Cells per word.
    pub const PER_WORD: u32 = 4;
    /// Quanta per nat.
    pub const SCALE: f64 = 8.0;
    /// Largest |quantum|.
    pub const MAX_Q: i32 = 127;

    /// `ℓ` of a code.
    pub fn llr(code: u32) -> f64 {
        (code as u8 as i8) as f64 / SCALE
    }

    /// The code of `ℓ` (rounded, saturated; NaN is no evidence).
    pub fn encode(llr: f64) -> u32 {
        if llr.is_nan() {
            return NONE;
        }
        let q = (llr * SCALE).round().clamp(-(MAX_Q as f64), MAX_Q as f64) as i32;
        (q as i8 as u8) as u32
    }
}

/// Per-dispatch parameters of `hmm_em`. Keep in sync with `struct HmmParams` in
/// `shaders/shared/hmm.wgsl` (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct HmmParams {
    /// Cells in this dispatch (the code words hold `words_per_step·16 ≥ n_cells` cells per step).
    pub n_cells: u32,
    /// Time steps `ζ + 1`.
    pub n_steps: u32,
    /// Code words per time step.
    pub words_per_step: u32,
    /// Which slot of the `active` counters this iteration counts unconverged cells in.
    pub slot: u32,
    /// The Beta prior on `p01` and on `p10` (MAP-EM): `α − 1`, pseudo-transitions.
    pub prior_move: f32,
    /// `β − 1`, pseudo-steps without a transition.
    pub prior_stay: f32,
    /// Convergence: `|ΔlogL| ≤ tol_ll·|logL|` and …
    pub tol_ll: f32,
    /// … `max(|Δa|, |Δb|) ≤ tol_param`.
    pub tol_param: f32,
}

impl HmmParams {
    /// Parameters for `n_cells` cells × `n_steps` steps (words per step derived; slot 0).
    pub fn new(
        n_cells: u32,
        n_steps: u32,
        prior_move: f32,
        prior_stay: f32,
        tol_ll: f32,
        tol_param: f32,
    ) -> Self {
        HmmParams {
            n_cells,
            n_steps,
            words_per_step: n_cells.div_ceil(hmm_code::PER_WORD),
            slot: 0,
            prior_move,
            prior_stay,
            tol_ll,
            tol_param,
        }
    }
}

/// The E-step statistics of one cell at the current parameters of `hmm-mrf`'s MAP-EM (output of
/// `hmm_stats`, input of the M-step kernels). Keep in sync with `struct HmmStats` in
/// `shaders/shared/hmm.wgsl` (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct HmmStats {
    /// Expected transition counts `(N00, N01, N10, N11)`.
    pub n: [f32; 4],
    /// `ln p(O | θ)` at the parameters of the E-step.
    pub loglik: f32,
    /// `P(s₀ = 1)`: read by the E-step, replaced by its `γ₀(1)` (observed cells only).
    pub rho1: f32,
    /// Observed steps.
    pub n_obs: u32,
    /// [`hmm_flag::UNOBSERVED`] set by the host for cells known to have no observations: the
    /// E-step skips them (their counts stay 0).
    pub flags: u32,
}

/// Parameters of the `hmm-mrf` M-step kernels (`hmm_mrf_grad`, `hmm_mrf_objective`,
/// `hmm_mrf_step`): the grid, the Gaussian MRF prior over the log-odds transition maps `u`, `v`
/// (docs/methods.md G.1) and the line-search step `alpha`. f64 throughout: the line search compares
/// objective values that differ in their 10th digit. Keep in sync with `struct HmmMrfParams` in
/// `shaders/shared/hmm.wgsl` (64 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct HmmMrfParams {
    /// Grid width (cells).
    pub width: u32,
    /// Grid height (cells).
    pub height: u32,
    /// `width × height`.
    pub n_cells: u32,
    /// Where the prior's energy lives ([`hmm_mrf_space`]): on the log odds `u, v` themselves, or on
    /// the probabilities `σ(u), σ(v)` (G.1's `prob-space` variant; the iterate stays in log odds).
    pub space: u32,
    /// Coupling β.
    pub beta: f64,
    /// Weak prior precision λ towards `(mu_u, mu_v)`.
    pub lambda: f64,
    /// Prior mean of the first map, in the prior's space (a log odds, or a probability).
    pub mu_u: f64,
    /// Prior mean of the second map.
    pub mu_v: f64,
    /// Diagonal pair weight (0: first-order neighbourhood).
    pub w_diag: f64,
    /// Step along the preconditioned ascent direction `d = g ⊘ |h|` (objective and step kernels).
    pub alpha: f64,
}

/// Values of [`HmmMrfParams::space`]. Keep in sync with `shaders/shared/hmm_mrf.wgsl`.
pub mod hmm_mrf_space {
    /// The Gaussian MRF energy on the log odds `u = logit(p01)`, `v = logit(p10)` (G.1).
    pub const LOGIT: u32 = 0;
    /// The same energy on `p01 = σ(u)`, `p10 = σ(v)` (G.1's `prob-space` variant).
    pub const PROB: u32 = 1;
}

/// One cell's HMM state across EM iterations. Keep in sync with `struct HmmCell` in
/// `shaders/shared/hmm.wgsl` (32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct HmmCell {
    /// `a = p01 = P(free → occupied)`.
    pub a: f32,
    /// `b = p10 = P(occupied → free)`.
    pub b: f32,
    /// `ρ₁ = P(s₀ = occupied)`.
    pub rho1: f32,
    /// Log-likelihood of the cell's observations at the parameters *before* the last iteration.
    pub loglik: f32,
    /// EM iterations run.
    pub iters: u32,
    /// Bits of [`hmm_flag`].
    pub flags: u32,
    /// Observed steps (`o ≠ N`).
    pub n_obs: u32,
    /// Padding.
    pub pad: u32,
}

impl HmmCell {
    /// EM's start: `p01 = a`, `p10 = b`, `ρ₁ = 0.5`, nothing run yet.
    pub fn start(a: f32, b: f32) -> Self {
        HmmCell {
            a,
            b,
            rho1: 0.5,
            ..HmmCell::default()
        }
    }
}

/// [`HmmCell::flags`].
pub mod hmm_flag {
    /// EM has converged (the cell is frozen).
    pub const CONVERGED: u32 = 1;
    /// Never observed: not estimated.
    pub const UNOBSERVED: u32 = 2;
}

/// The grids of the multigrid kernels (`mg_restrict`, `mg_prolong`, `mg_coarse_solve`): a row band of
/// a fine grid and the whole grid one level down, whose cell `(cc, kc)` is the aggregate of fine cells
/// `(2cc .. 2cc + 2) × (2kc .. 2kc + 2)` clipped to the grid (`crate::mg_restrict`). Keep in sync with
/// `struct MgParams` in `shaders/shared/mg.wgsl` (32 bytes).
///
/// Layout as [`MrfParams`]: fine `r` holds the band's `rows × width` values, fine `x` the halo layout
/// `(rows + 2) × width`; the coarse grid is one band (`b`: `coarse_width × coarse rows`, `x`: halo
/// layout with `coarse_width`-wide halo rows).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct MgParams {
    /// Fine grid width (cells).
    pub width: u32,
    /// Fine grid height (all bands).
    pub height: u32,
    /// First fine row of this band: even, so that every aggregate lies in one band.
    pub row0: u32,
    /// Fine rows of this band.
    pub rows: u32,
    /// Coarse grid width, `width.div_ceil(2)` (for `mg_coarse_solve`: the coarsest grid's width).
    pub coarse_width: u32,
    /// `mg_prolong`: the scale of the coarse correction.
    pub scale: f32,
    /// `mg_coarse_solve`: cells of the coarsest grid (the order of its dense inverse).
    pub cells: u32,
    /// Padding (uniform structs are 16-byte multiples).
    pub pad: u32,
}

impl MgParams {
    /// Coarse rows `kc0 .. kc1` that the band's aggregates cover.
    pub fn coarse_rows(&self) -> (u32, u32) {
        (self.row0 / 2, (self.row0 + self.rows).div_ceil(2))
    }
}
