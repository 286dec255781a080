//! The calibrated `mrf-predict` on row tiles: a two-level restricted additive Schwarz iteration
//! (issue 17). `mrf-predict` couples every cell to every other through the unobserved regions, so
//! no halo makes a tile exact on its own; tiles solve their part with the rest of the grid frozen,
//! and a coarse problem over blocks of the whole grid carries what the tiles cannot see.
//!
//! One round from the iterate `x` (the posterior mode's energy `E` of [`super::laplace`]):
//! 1. **Local solves** (every tile independently): Newton on the tile's rows plus `overlap` rows
//!    each side, every cell outside that window held at `x` ([`FixedRows`]: the window's energy is
//!    `E` with the outside frozen); the tile keeps its own rows, `z` (restricted additive Schwarz).
//! 2. **Coarse correction** (global, small): with `P` the piecewise-constant prolongation from
//!    blocks of `block × block` cells (block rows start at each tile's first row, so a block never
//!    straddles two tiles), one Newton step of `E` restricted to `z + P e`:
//!    `(Pᵀ H(z) P) e = −Pᵀ ∇E(z)`, then `x ← z + P e`. Aggregation makes `Pᵀ H P` a 9-point system
//!    on the blocks (the diagonal sums `n σ(1−σ) + λ` over a block, the couplings count the fine
//!    pairs between two blocks), solved by Jacobi-CG. Each tile contributes the sums over its own
//!    rows ([`block_sums`]); the pairs across a tile seam come from the two rows at the seam.
//!
//! Stop when a round's local solves moved no cell by more than `tol` and the coarse step is below
//! `tol` too (log odds): the local solves are exact to their Newton tolerance, so a round that moves
//! nothing is at the whole-grid mode's fixed point. Each local problem is strictly convex (E is),
//! so every local solve is well posed from any iterate.
//!
//! Choices (the spec is silent on tiling): a round starts every tile from the same iterate (additive:
//! tiles of one round run in parallel, as a job array); the coarse step is capped at
//! [`COARSE_STEP_MAX`] log odds per block (a trust region for the first rounds, where the
//! quadratic model of the softplus data term is poor); `overlap` ≥ [`MIN_OVERLAP`] so the final
//! variance's blocks and windows lie inside every tile's window (then the tiled variance equals the
//! whole grid's bit for bit, given the same mode).
//!
//! [`schwarz_mrf`] runs the iteration in one process (tests, and the measure of the round count);
//! `crate::jobs` runs the same steps as tile jobs, one round per job wave.

use std::time::Instant;

use super::beam_model::{BeamCounts, occupancy};
use super::laplace::{
    FixedRows, MrfModel, MrfPrior, NewtonOptions, NewtonReport, energy, initial_guess,
    newton_mrf_fixed, newton_system, precision_at_fixed,
};
use super::mrf::{layers_with, push_beam_probability};
use crate::error::{Error, Result};
use crate::evidence::{Backend, Counts};
use crate::grid::{GridGeometry, LayerSet, RowBand};
use crate::solver::variance::{DEFAULT_LOCAL_RADIUS, LOCAL_BLOCK, variance_local_rows};

/// Default overlap rows on each side of a tile's own rows.
pub const DEFAULT_OVERLAP: u32 = 24;

/// Smallest overlap: the final variance's blocks ([`LOCAL_BLOCK`] rows, aligned to the grid) and
/// their windows ([`DEFAULT_LOCAL_RADIUS`]) must lie inside the tile's window.
pub const MIN_OVERLAP: u32 = (LOCAL_BLOCK - 1 + DEFAULT_LOCAL_RADIUS) as u32;

/// Default side of the coarse blocks, cells.
pub const DEFAULT_BLOCK: u32 = 16;

/// Default stopping tolerance (log odds): a round moved no cell by more.
pub const DEFAULT_TOL: f64 = 1e-4;

/// Default most rounds.
pub const DEFAULT_MAX_ROUNDS: usize = 40;

/// Newton step tolerance of the local solves (log odds): tighter than [`DEFAULT_TOL`], so a round's
/// change measures the iteration, not the local solver.
pub const LOCAL_STEP_TOL: f64 = 1e-6;

/// Largest coarse step per block, log odds (a trust region, module docs).
pub const COARSE_STEP_MAX: f64 = 4.0;

/// How to iterate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SchwarzOptions {
    /// Overlap rows each side of a tile.
    pub overlap: u32,
    /// Side of the coarse blocks, cells.
    pub block: u32,
    /// Stop when a round moves no cell by more than this (log odds).
    pub tol: f64,
    /// Most rounds (the result of the last is kept, `converged: false`, if the tolerance was not met).
    pub max_rounds: usize,
}

impl Default for SchwarzOptions {
    fn default() -> Self {
        SchwarzOptions {
            overlap: DEFAULT_OVERLAP,
            block: DEFAULT_BLOCK,
            tol: DEFAULT_TOL,
            max_rounds: DEFAULT_MAX_ROUNDS,
        }
    }
}

impl SchwarzOptions {
    /// Reject options outside their domain.
    pub fn validate(&self) -> Result<()> {
        if self.overlap < MIN_OVERLAP {
            return Err(Error::Param(format!(
                "Schwarz overlap {} rows: at least {MIN_OVERLAP} (the variance windows)",
                self.overlap
            )));
        }
        if self.block == 0 || self.tol.is_nan() || self.tol <= 0.0 || self.max_rounds == 0 {
            return Err(Error::Param(format!(
                "Schwarz block {}, tolerance {}, rounds {}: all must be positive",
                self.block, self.tol, self.max_rounds
            )));
        }
        Ok(())
    }

    /// The local solves' Newton options (the run's linear solver, [`LOCAL_STEP_TOL`]).
    pub fn local_newton(&self, run: &NewtonOptions) -> NewtonOptions {
        NewtonOptions {
            step_tol: LOCAL_STEP_TOL,
            max_steps: run.max_steps.max(60),
            ..*run
        }
    }
}

/// A tile's rows: its own (`interior`), the local solve's window (`overlap` rows more each side,
/// within the grid) and the window with the fixed rows just outside it (`ring`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileWindows {
    /// The tile's own rows.
    pub interior: RowBand,
    /// The local solve's rows.
    pub solve: RowBand,
    /// `solve` and the row beyond each of its edges (where the grid has one).
    pub ring: RowBand,
}

fn grow(band: RowBand, by: u32, height: u32) -> RowBand {
    let lo = band.row0.saturating_sub(by);
    let hi = (band.row0 + band.rows + by).min(height);
    RowBand {
        row0: lo,
        rows: hi - lo,
    }
}

/// The windows of the tile `interior` on a grid of `height` rows.
pub fn windows(height: u32, interior: RowBand, overlap: u32) -> TileWindows {
    let solve = grow(interior, overlap, height);
    TileWindows {
        interior,
        solve,
        ring: grow(solve, 1, height),
    }
}

/// Rows `part` of a row-major field `v` laid out on rows `of` (`width` columns).
pub fn rows_of(v: &[f64], width: u32, of: RowBand, part: RowBand) -> &[f64] {
    debug_assert!(part.row0 >= of.row0 && part.row0 + part.rows <= of.row0 + of.rows);
    let w = width as usize;
    let k0 = (part.row0 - of.row0) as usize * w;
    &v[k0..k0 + part.rows as usize * w]
}

/// The counts of rows `part` of `beams` (laid out on rows `of` of `geometry`).
pub fn beams_rows(
    beams: &BeamCounts,
    geometry: &GridGeometry,
    of: RowBand,
    part: RowBand,
) -> BeamCounts {
    let w = geometry.width;
    BeamCounts {
        geometry: geometry.rows(part),
        hits: rows_of(&beams.hits, w, of, part).to_vec(),
        misses: rows_of(&beams.misses, w, of, part).to_vec(),
    }
}

/// The fixed rows of a local solve: the ring's rows outside the solve window.
fn fixed_rows(x_ring: &[f64], width: u32, win: &TileWindows) -> FixedRows {
    let row = |r: u32| rows_of(x_ring, width, win.ring, RowBand { row0: r, rows: 1 }).to_vec();
    FixedRows {
        south: (win.ring.row0 < win.solve.row0).then(|| row(win.ring.row0)),
        north: (win.ring.row0 + win.ring.rows > win.solve.row0 + win.solve.rows)
            .then(|| row(win.solve.row0 + win.solve.rows)),
    }
}

/// The coarse grid: blocks of `block` columns, and block rows of `block` rows counted from each
/// tile's first row (the last block row of a tile may be shorter).
#[derive(Debug, Clone)]
pub struct CoarseGrid {
    width: u32,
    block: u32,
    ncols: usize,
    /// Column widths of the block columns.
    col_width: Vec<u32>,
    /// Block rows, south to north.
    block_rows: Vec<RowBand>,
    /// Grid row → block row.
    row_block: Vec<u32>,
}

impl CoarseGrid {
    /// The coarse grid of `geometry` cut into `tiles` (a partition of its rows, any order).
    pub fn new(geometry: &GridGeometry, tiles: &[RowBand], block: u32) -> Result<Self> {
        let mut sorted = tiles.to_vec();
        sorted.sort_by_key(|t| t.row0);
        let mut next = 0;
        let mut block_rows = Vec::new();
        for t in &sorted {
            if t.row0 != next || t.rows == 0 {
                return Err(Error::Param(format!(
                    "internal: tiles {sorted:?} do not partition {} rows",
                    geometry.height
                )));
            }
            let mut r = t.row0;
            while r < t.row0 + t.rows {
                let n = block.min(t.row0 + t.rows - r);
                block_rows.push(RowBand { row0: r, rows: n });
                r += n;
            }
            next = t.row0 + t.rows;
        }
        if next != geometry.height {
            return Err(Error::Param(format!(
                "internal: tiles {sorted:?} do not partition {} rows",
                geometry.height
            )));
        }
        let mut row_block = vec![0; geometry.height as usize];
        for (i, b) in block_rows.iter().enumerate() {
            row_block[b.row0 as usize..(b.row0 + b.rows) as usize].fill(i as u32);
        }
        let ncols = geometry.width.div_ceil(block) as usize;
        let col_width = (0..ncols as u32)
            .map(|j| block.min(geometry.width - j * block))
            .collect();
        Ok(CoarseGrid {
            width: geometry.width,
            block,
            ncols,
            col_width,
            block_rows,
            row_block,
        })
    }

    /// Coarse cells.
    pub fn len(&self) -> usize {
        self.ncols * self.block_rows.len()
    }

    /// Always false: a grid has at least one block.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The block of cell (`row`, `col`) of the grid.
    fn index(&self, row: u32, col: u32) -> usize {
        self.row_block[row as usize] as usize * self.ncols + (col / self.block) as usize
    }

    /// The coarse cells of the block rows inside `band` (a tile's rows): a contiguous range.
    fn range(&self, band: RowBand) -> std::ops::Range<usize> {
        let b0 = self.row_block[band.row0 as usize] as usize;
        let b1 = self.row_block[(band.row0 + band.rows - 1) as usize] as usize + 1;
        b0 * self.ncols..b1 * self.ncols
    }

    /// Add `P e` to `x`, laid out on rows `band` of the grid (`width` = the grid's).
    pub fn prolong(&self, e: &[f64], band: RowBand, x: &mut [f64]) {
        for (k, row) in x.chunks_exact_mut(self.width as usize).enumerate() {
            let r = band.row0 + k as u32;
            for (c, v) in row.iter_mut().enumerate() {
                *v += e[self.index(r, c as u32)];
            }
        }
    }
}

/// A tile's share of the coarse problem at its own rows' values `z`: per coarse cell of its rows,
/// the sum of `∇E` (data, λ, and the prior pairs inside the tile) and of the curvature
/// `n σ(1−σ) + λ`; and the same terms' energy.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BlockSums {
    /// Σ ∂E/∂x over each coarse cell of the tile (the pairs across its seams excluded).
    pub gradient: Vec<f64>,
    /// Σ (data curvature + λ) over each coarse cell.
    pub curvature: Vec<f64>,
    /// The tile's energy (its cells' data and λ terms, the pairs inside it).
    pub energy: f64,
}

/// [`BlockSums`] of tile `band` from its counts `beams` (its rows) and values `z`.
pub fn block_sums(
    grid: &CoarseGrid,
    band: RowBand,
    beams: &BeamCounts,
    model: &MrfModel,
    z: &[f64],
) -> BlockSums {
    // The Newton system of the tile alone (its outside absent): b = −(data + λ + inside pairs).
    let sys = newton_system(beams, model, z);
    let range = grid.range(band);
    let (mut g, mut d) = (vec![0.0; range.len()], vec![0.0; range.len()]);
    let w = beams.geometry.width as usize;
    for (i, (b, di)) in sys.b.iter().zip(&sys.d).enumerate() {
        let (k, c) = ((i / w) as u32 + band.row0, (i % w) as u32);
        let j = grid.index(k, c) - range.start;
        g[j] -= b;
        d[j] += di;
    }
    BlockSums {
        gradient: g,
        curvature: d,
        energy: energy(beams, model, z),
    }
}

/// Two neighbouring tiles' rows at their seam: grid row `north_row − 1` (the top of the south
/// tile) and `north_row` (the bottom of the north tile).
#[derive(Debug, Clone, Copy)]
pub struct Seam<'a> {
    /// The north tile's first row.
    pub north_row: u32,
    /// Values of row `north_row − 1`.
    pub south: &'a [f64],
    /// Values of row `north_row`.
    pub north: &'a [f64],
}

/// What the coarse step did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CoarseReport {
    /// Coarse cells.
    pub cells: usize,
    /// CG iterations.
    pub iterations: usize,
    /// Final relative residual of the coarse solve.
    pub rel_residual: f64,
    /// Largest |e| applied (after the trust region), log odds.
    pub step_max: f64,
    /// Largest |Pᵀ ∇E| over the coarse cells (the restricted gradient at `z`).
    pub gradient_max: f64,
    /// `E(z)`: the whole grid's energy at the round's result, before the coarse step.
    pub energy: f64,
}

/// The coarse step at `z` from every tile's [`BlockSums`] (with its rows) and the seams between
/// neighbouring tiles (module docs). Deterministic: every tile job computes it from the same files
/// and gets the same `e`.
pub fn coarse_correction(
    grid: &CoarseGrid,
    prior: &MrfPrior,
    sums: &[(RowBand, &BlockSums)],
    seams: &[Seam<'_>],
) -> Result<(Vec<f64>, CoarseReport)> {
    let n = grid.len();
    let (mut g, mut dsum) = (vec![0.0; n], vec![0.0; n]);
    let mut e_total = 0.0;
    for (band, s) in sums {
        let r = grid.range(*band);
        if s.gradient.len() != r.len() || s.curvature.len() != r.len() {
            return Err(Error::Param(format!(
                "internal: block sums of {} cells for a tile of {}",
                s.gradient.len(),
                r.len()
            )));
        }
        g[r.clone()].copy_from_slice(&s.gradient);
        dsum[r].copy_from_slice(&s.curvature);
        e_total += s.energy;
    }
    let (c, wd) = (prior.coupling, prior.w_diag);
    for seam in seams {
        let (s, nr) = (seam.south, seam.north);
        let width = s.len();
        for (col, &sc) in s.iter().enumerate() {
            let bs = grid.index(seam.north_row - 1, col as u32);
            let mut pair = |j: usize, w: f64| {
                let f = c * w * (sc - nr[j]);
                g[bs] += f;
                g[grid.index(seam.north_row, j as u32)] -= f;
                e_total += 0.5 * c * w * (sc - nr[j]).powi(2);
            };
            pair(col, 1.0);
            if wd != 0.0 {
                if col > 0 {
                    pair(col - 1, wd);
                }
                if col + 1 < width {
                    pair(col + 1, wd);
                }
            }
        }
    }
    let op = CoarseOperator::new(grid, c, wd, dsum);
    let rhs: Vec<f64> = g.iter().map(|v| -v).collect();
    let (mut e, iterations, rel_residual) = op.solve(&rhs);
    let big = e.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if big > COARSE_STEP_MAX {
        let s = COARSE_STEP_MAX / big;
        e.iter_mut().for_each(|v| *v *= s);
    }
    Ok((
        e,
        CoarseReport {
            cells: n,
            iterations,
            rel_residual,
            step_max: big.min(COARSE_STEP_MAX),
            gradient_max: g.iter().fold(0.0f64, |m, v| m.max(v.abs())),
            energy: e_total,
        },
    ))
}

/// `Pᵀ H P` on the coarse grid: the summed curvature on the diagonal plus the aggregated
/// Laplacian, whose weight between two blocks counts the fine pairs between them.
struct CoarseOperator {
    ncols: usize,
    nrows: usize,
    coupling: f64,
    diag: Vec<f64>,
    /// Weight to the east neighbour, the north, north-east and north-west ones (0 where none).
    east: Vec<f64>,
    north: Vec<f64>,
    north_east: Vec<f64>,
    north_west: Vec<f64>,
}

impl CoarseOperator {
    fn new(grid: &CoarseGrid, coupling: f64, wd: f64, dsum: Vec<f64>) -> Self {
        let (nc, nr) = (grid.ncols, grid.block_rows.len());
        let n = nc * nr;
        let (mut east, mut north) = (vec![0.0; n], vec![0.0; n]);
        let (mut north_east, mut north_west) = (vec![0.0; n], vec![0.0; n]);
        for br in 0..nr {
            let h = grid.block_rows[br].rows as f64;
            for bc in 0..nc {
                let i = br * nc + bc;
                let w = grid.col_width[bc] as f64;
                if bc + 1 < nc {
                    east[i] = h + 2.0 * (h - 1.0) * wd;
                }
                if br + 1 < nr {
                    north[i] = w + 2.0 * (w - 1.0) * wd;
                    if bc + 1 < nc {
                        north_east[i] = wd;
                    }
                    if bc > 0 {
                        north_west[i] = wd;
                    }
                }
            }
        }
        let mut diag = dsum;
        for br in 0..nr {
            for bc in 0..nc {
                let i = br * nc + bc;
                let mut s = east[i] + north[i] + north_east[i] + north_west[i];
                if bc > 0 {
                    s += east[i - 1];
                }
                if br > 0 {
                    let j = i - nc;
                    s += north[j];
                    if bc > 0 {
                        s += north_east[j - 1];
                    }
                    if bc + 1 < nc {
                        s += north_west[j + 1];
                    }
                }
                diag[i] += coupling * s;
            }
        }
        CoarseOperator {
            ncols: nc,
            nrows: nr,
            coupling,
            diag,
            east,
            north,
            north_east,
            north_west,
        }
    }

    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let nc = self.ncols;
        for (y, (&d, &xi)) in y.iter_mut().zip(self.diag.iter().zip(x)) {
            *y = d * xi;
        }
        let c = self.coupling;
        for br in 0..self.nrows {
            for bc in 0..nc {
                let i = br * nc + bc;
                let mut pair = |j: usize, w: f64| {
                    if w != 0.0 {
                        y[i] -= c * w * x[j];
                        y[j] -= c * w * x[i];
                    }
                };
                if bc + 1 < nc {
                    pair(i + 1, self.east[i]);
                }
                if br + 1 < self.nrows {
                    pair(i + nc, self.north[i]);
                    if bc + 1 < nc {
                        pair(i + nc + 1, self.north_east[i]);
                    }
                    if bc > 0 {
                        pair(i + nc - 1, self.north_west[i]);
                    }
                }
            }
        }
    }

    /// Jacobi-preconditioned CG from 0 to a relative residual of 1e-10 (sequential: the same
    /// result in every process).
    fn solve(&self, b: &[f64]) -> (Vec<f64>, usize, f64) {
        let n = b.len();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let bnorm = dot(b, b).sqrt();
        let mut x = vec![0.0; n];
        if bnorm == 0.0 {
            return (x, 0, 0.0);
        }
        let mut r = b.to_vec();
        let mut z: Vec<f64> = r.iter().zip(&self.diag).map(|(r, d)| r / d).collect();
        let mut p = z.clone();
        let mut rz = dot(&r, &z);
        let mut q = vec![0.0; n];
        let max_iters = 10 * n + 100;
        let mut it = 0;
        let mut rel = 1.0;
        while it < max_iters {
            self.apply(&p, &mut q);
            let alpha = rz / dot(&p, &q);
            for i in 0..n {
                x[i] += alpha * p[i];
                r[i] -= alpha * q[i];
            }
            it += 1;
            rel = dot(&r, &r).sqrt() / bnorm;
            if rel < 1e-10 {
                break;
            }
            for i in 0..n {
                z[i] = r[i] / self.diag[i];
            }
            let rz_new = dot(&r, &z);
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n {
                p[i] = z[i] + beta * p[i];
            }
        }
        (x, it, rel)
    }
}

/// One tile's local solve of a round.
#[derive(Debug, Clone)]
pub struct TileRound {
    /// The tile's own rows after the solve.
    pub z: Vec<f64>,
    /// Largest |z − x| over the tile's rows (x: the round's starting iterate).
    pub change: f64,
    /// The tile's share of the coarse step at `z`.
    pub sums: BlockSums,
    /// The local Newton iteration.
    pub newton: NewtonReport,
}

/// The local solve of tile `win` from the iterate `x_ring` (its ring rows), with `beams` the
/// (registered) counts of its solve rows.
#[expect(
    clippy::too_many_arguments,
    reason = "the tile's data and the solver's options"
)]
pub fn tile_round(
    grid: &CoarseGrid,
    geometry: &GridGeometry,
    win: &TileWindows,
    beams: &BeamCounts,
    x_ring: &[f64],
    model: &MrfModel,
    newton: &NewtonOptions,
    backend: Backend,
    max_tile_cells: Option<u64>,
) -> Result<TileRound> {
    let w = geometry.width;
    let fixed = fixed_rows(x_ring, w, win);
    let x0 = rows_of(x_ring, w, win.ring, win.solve);
    let (x, rep) = newton_mrf_fixed(
        beams,
        model,
        Some(x0),
        newton,
        backend,
        max_tile_cells,
        &fixed,
    )?;
    let z = rows_of(&x, w, win.solve, win.interior).to_vec();
    let before = rows_of(x_ring, w, win.ring, win.interior);
    let change = z
        .iter()
        .zip(before)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    let own = beams_rows(beams, geometry, win.solve, win.interior);
    let sums = block_sums(grid, win.interior, &own, model, &z);
    Ok(TileRound {
        z,
        change,
        sums,
        newton: rep,
    })
}

/// The first iterate on rows `ring`: the Newton start of the whole-grid run ([`initial_guess`]),
/// a per-cell function of the counts `beams` (of those rows).
pub fn start(beams: &BeamCounts, model: &MrfModel) -> Vec<f64> {
    initial_guess(beams, &model.prior)
}

/// The layers of tile `win` at the converged iterate `x_ring` (its ring rows): the calibrated
/// map's layers of its own rows, with the Laplace variance of the whole grid's precision
/// (principal submatrix on the solve rows, grid-aligned blocks: [`variance_local_rows`]).
/// `counts`: the tile's own rows' counts (the `hits`/`misses`/`observed` layers); `beams`: the
/// registered counts of its solve rows; `theta`: the occupancy threshold.
pub fn tile_layers(
    geometry: &GridGeometry,
    win: &TileWindows,
    counts: &Counts,
    beams: &BeamCounts,
    x_ring: &[f64],
    model: &MrfModel,
    theta: f64,
) -> Result<LayerSet> {
    let w = geometry.width;
    let fixed = fixed_rows(x_ring, w, win);
    let x = rows_of(x_ring, w, win.ring, win.solve);
    let h = precision_at_fixed(beams, model, x, &fixed);
    let k0 = (win.interior.row0 - win.solve.row0) as usize;
    let var = variance_local_rows(
        &h,
        DEFAULT_LOCAL_RADIUS,
        win.solve.row0 as usize,
        (k0, k0 + win.interior.rows as usize),
    )?;
    let xi = rows_of(x, w, win.solve, win.interior);
    let p: Vec<f32> = xi
        .iter()
        .zip(&var)
        .map(|(&m, &v)| occupancy(m, v, theta) as f32)
        .collect();
    let mut set = layers_with(counts, p, xi, Some(&var));
    push_beam_probability(&mut set, xi, &var, &model.rates);
    Ok(set)
}

/// What the iteration did (`report.json` → `schwarz`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SchwarzReport {
    /// Rounds run.
    pub rounds: usize,
    /// Whether the tolerance was met.
    pub converged: bool,
    /// The tolerance, log odds.
    pub tol: f64,
    /// Per round: the largest change of the local solves.
    pub change: Vec<f64>,
    /// Per round: the coarse step's report.
    pub coarse: Vec<CoarseReport>,
    /// Per round: the most Newton steps of any local solve.
    pub newton_steps_max: Vec<usize>,
    /// Seconds (in one process).
    pub seconds: f64,
    /// Per round of a tile job: its slowest tile's wall seconds (empty in one process).
    #[serde(default)]
    pub tile_seconds_max: Vec<f64>,
    /// Per round of a tile job: its largest tile peak memory, bytes (empty in one process).
    #[serde(default)]
    pub tile_peak_rss_bytes_max: Vec<Option<u64>>,
}

impl SchwarzReport {
    /// Add round `r`'s figures; returns whether the iteration has converged.
    pub fn push(&mut self, change: f64, coarse: CoarseReport, newton_steps: usize) -> bool {
        let done = change < self.tol && coarse.step_max < self.tol;
        self.rounds += 1;
        self.change.push(change);
        self.coarse.push(coarse);
        self.newton_steps_max.push(newton_steps);
        self.converged = done;
        done
    }
}

/// The Schwarz iteration in one process: the mode of `E` on `beams` (the whole grid, registered)
/// through `tiles` (a partition of its rows). Returns the mode and the report.
pub fn schwarz_mrf(
    beams: &BeamCounts,
    model: &MrfModel,
    tiles: &[RowBand],
    opts: &SchwarzOptions,
    newton: &NewtonOptions,
    backend: Backend,
) -> Result<(Vec<f64>, SchwarzReport)> {
    opts.validate()?;
    let t = Instant::now();
    let g = beams.geometry;
    let all = RowBand {
        row0: 0,
        rows: g.height,
    };
    let grid = CoarseGrid::new(&g, tiles, opts.block)?;
    let local = opts.local_newton(newton);
    let mut x = start(beams, model);
    let mut rep = SchwarzReport {
        tol: opts.tol,
        ..SchwarzReport::default()
    };
    let mut sorted = tiles.to_vec();
    sorted.sort_by_key(|b| b.row0);
    for _ in 0..opts.max_rounds {
        let mut z = x.clone();
        let mut sums = Vec::new();
        let (mut change, mut steps) = (0.0f64, 0);
        for &tile in &sorted {
            let win = windows(g.height, tile, opts.overlap);
            let b = beams_rows(beams, &g, all, win.solve);
            let r = tile_round(
                &grid,
                &g,
                &win,
                &b,
                rows_of(&x, g.width, all, win.ring),
                model,
                &local,
                backend,
                None,
            )?;
            let w = g.width as usize;
            let k0 = tile.row0 as usize * w;
            z[k0..k0 + r.z.len()].copy_from_slice(&r.z);
            change = change.max(r.change);
            steps = steps.max(r.newton.steps);
            sums.push((tile, r.sums));
        }
        let seams: Vec<Seam<'_>> = sorted
            .windows(2)
            .map(|p| {
                let row = |r: u32| rows_of(&z, g.width, all, RowBand { row0: r, rows: 1 });
                Seam {
                    north_row: p[1].row0,
                    south: row(p[1].row0 - 1),
                    north: row(p[1].row0),
                }
            })
            .collect();
        let refs: Vec<(RowBand, &BlockSums)> = sums.iter().map(|(b, s)| (*b, s)).collect();
        let (e, crep) = coarse_correction(&grid, &model.prior, &refs, &seams)?;
        drop(seams);
        grid.prolong(&e, all, &mut z);
        x = z;
        if rep.push(change, crep, steps) {
            break;
        }
    }
    rep.seconds = t.elapsed().as_secs_f64();
    Ok((x, rep))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::methods::static_map::beam_model::SensorRates;
    use crate::methods::static_map::laplace::newton_mrf;
    use crate::methods::static_map::laplace::tests::random_counts;

    fn model(coupling: f64, lambda: f64) -> MrfModel {
        MrfModel {
            prior: MrfPrior {
                coupling,
                w_diag: 1.0,
                lambda,
                mu0: -2.0,
            },
            rates: SensorRates::default(),
        }
    }

    /// A grid of random counts with a large unobserved hole: the case the coarse step exists for.
    fn holed(w: u32, h: u32, seed: u64) -> BeamCounts {
        let mut c = random_counts(w, h, seed);
        for k in h / 5..h - h / 5 {
            for col in w / 4..w - w / 4 {
                let i = (k * w + col) as usize;
                c.hits[i] = 0.0;
                c.misses[i] = 0.0;
            }
        }
        c
    }

    fn tiles_of(h: u32, rows: u32) -> Vec<RowBand> {
        let mut out = Vec::new();
        let mut r = 0;
        while r < h {
            let n = rows.min(h - r);
            out.push(RowBand { row0: r, rows: n });
            r += n;
        }
        out
    }

    #[test]
    fn fixed_rows_make_the_window_energy_the_frozen_whole_grid_energy() {
        // E of the whole grid with the outside of a window frozen differs from the window's
        // energy_fixed by a constant: compare differences between two window states.
        let c = random_counts(11, 17, 5);
        let m = model(0.7, 1e-2);
        let g = c.geometry;
        let all = RowBand { row0: 0, rows: 17 };
        let win = windows(17, RowBand { row0: 6, rows: 3 }, 4);
        let mut rng = kernels_ref::rng::SplitMix64::new(3);
        let x: Vec<f64> = (0..g.len()).map(|_| rng.range(-4.0, 3.0)).collect();
        let mut y = x.clone();
        let w = g.width as usize;
        for v in &mut y[win.solve.row0 as usize * w..(win.solve.row0 + win.solve.rows) as usize * w]
        {
            *v += rng.range(-1.0, 1.0);
        }
        let b = beams_rows(&c, &g, all, win.solve);
        let fx = fixed_rows(rows_of(&x, g.width, all, win.ring), g.width, &win);
        let e_win = |v: &[f64]| {
            crate::methods::static_map::laplace::energy_fixed(
                &b,
                &m,
                rows_of(v, g.width, all, win.solve),
                &fx,
            )
        };
        let whole = energy(&c, &m, &y) - energy(&c, &m, &x);
        let part = e_win(&y) - e_win(&x);
        assert!(
            (whole - part).abs() < 1e-9 * whole.abs().max(1.0),
            "{whole} vs {part}"
        );
    }

    /// The iteration reaches the whole-grid mode: 2–5 tiles, overlaps at the minimum, a hole
    /// wider than any tile, grids that are not multiples of the block.
    #[test]
    fn schwarz_reaches_the_whole_grid_mode() {
        for (w, h, rows, seed, coupling, lambda) in [
            (37, 61, 13, 1, 0.6, 1e-3),
            (50, 83, 29, 2, 0.1, 1e-3),
            (23, 40, 20, 3, 2.0, 1e-4),
        ] {
            let c = holed(w, h, seed);
            let m = model(coupling, lambda);
            let newton = NewtonOptions {
                step_tol: 1e-9,
                ..NewtonOptions::default()
            };
            let (whole, wrep) = newton_mrf(&c, &m, None, &newton, Backend::Cpu, None).unwrap();
            assert!(wrep.converged);
            let opts = SchwarzOptions {
                tol: 1e-7,
                block: 8,
                ..SchwarzOptions::default()
            };
            let (x, rep) =
                schwarz_mrf(&c, &m, &tiles_of(h, rows), &opts, &newton, Backend::Cpu).unwrap();
            let err = x
                .iter()
                .zip(&whole)
                .fold(0.0f64, |a, (p, q)| a.max((p - q).abs()));
            assert!(rep.converged, "{w}x{h}: {rep:?}");
            assert!(
                err < 1e-5,
                "{w}x{h}: max |Δx| {err:.2e} after {} rounds",
                rep.rounds
            );
        }
    }

    /// `CoarseOperator` is `Pᵀ H P`: applied to a coarse vector it equals `H` applied to the
    /// vector's prolongation, summed per block (blocks cut short by tile edges and the grid's).
    #[test]
    fn coarse_blocks_are_the_aggregated_galerkin_operator() {
        // Pᵀ H P applied to a coarse vector equals H applied to its prolongation, summed per block.
        let (w, h) = (19u32, 23u32);
        let c = random_counts(w, h, 9);
        let m = model(0.8, 1e-2);
        let g = c.geometry;
        let tiles = tiles_of(h, 10);
        let grid = CoarseGrid::new(&g, &tiles, 4).unwrap();
        let x = vec![0.3; g.len()];
        let sys = newton_system(&c, &m, &x);
        let op = CoarseOperator::new(&grid, m.prior.coupling, m.prior.w_diag, {
            let mut d = vec![0.0; grid.len()];
            for (i, di) in sys.d.iter().enumerate() {
                d[grid.index(i as u32 / w, i as u32 % w)] += di;
            }
            d
        });
        let mut rng = kernels_ref::rng::SplitMix64::new(1);
        let e: Vec<f64> = (0..grid.len()).map(|_| rng.range(-1.0, 1.0)).collect();
        let mut pe = vec![0.0; g.len()];
        grid.prolong(&e, RowBand { row0: 0, rows: h }, &mut pe);
        // H pe through the stencil (d and the Laplacian).
        let mut hpe = vec![0.0; g.len()];
        let mut xh = vec![0.0; g.len() + 2 * w as usize];
        xh[w as usize..w as usize + g.len()].copy_from_slice(&pe);
        kernels_ref::mrf_apply(&sys.params(0, 1.0), &sys.d, &xh, &mut hpe);
        let mut want = vec![0.0; grid.len()];
        for (i, v) in hpe.iter().enumerate() {
            want[grid.index(i as u32 / w, i as u32 % w)] += v;
        }
        let mut got = vec![0.0; grid.len()];
        op.apply(&e, &mut got);
        // The stencil kernel's parameters hold the coupling in f32: 1e-6 relative.
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6 * b.abs().max(1.0), "{a} vs {b}");
        }
    }
}
