//! The local-map GP solve of `grf` on the CPU by a dense Cholesky factorisation per local map
//! (faer), the alternative to the recursive update `grf_update` (docs/methods.md E.3) that the thesis
//! proposes and the GPU runs.
//!
//! Why: both compute the same posterior (E.2 ≡ E.3 in exact arithmetic; tested to 1e-9), but for
//! `M` training and `T` test points the recursion costs `≈ M²(M + T)` multiply-adds in a loop the
//! compiler cannot block, while the factorisation costs `M³/3 + M²T` in faer's blocked, vectorised
//! kernels. On real local maps (`M` ≈ 250, `T` = 64) that is several times fewer flops at several
//! times the rate (measured in `fieldmap bench --grf`, benches/PERFORMANCE.md), which is what makes
//! the calibrated `grf` — a Newton iteration of GP regressions plus a hyperparameter search —
//! affordable on the CPU. The recursion stays the reference and the GPU path
//! (`--grf-solver recursive` selects it on the CPU).
//!
//! Per local map: `A = K_TT + diag(σ²)`, `A = L Lᵀ`; `r = L⁻¹(y − μ₀)`, `V = L⁻¹ K_T*`; mean
//! `μ₀ + Vᵀ r`, variance `C(s, s) − ‖V_:j‖²` (clamped at 0, as the recursion clamps). A local map
//! whose `A` is not positive definite in floating point (the Euclidean triangle kernel is not
//! positive definite in 2-D) falls back to the recursion, which clamps its variances.
//!
//! Under the compactly supported kernels (Wendland, the default) most local maps take the envelope
//! factorisation of [`super::grf_envelope`] instead: the same posterior at a fraction of the flops.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, Par};
use kernels_ref::grf_update::{grf_covariance, grf_update_main};
use kernels_ref::types::{GrfParams, GrfTile};
use rayon::prelude::*;

use super::grf_band;
use super::grf_envelope::{envelope, flops as envelope_flops, posterior_envelope, y_support};

/// Which solver runs the local maps on the CPU (`--grf-solver`; the GPU always runs the recursion).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum GrfSolver {
    /// Cholesky per local map: the envelope factorisation under compact kernels where it saves
    /// flops (grf_envelope.rs), else dense (faer). The CPU default.
    Cholesky,
    /// The thesis's recursive, inversion-free update (`kernels_ref::grf_update`).
    Recursive,
}

/// Same contract as [`kernels_ref::grf_update`]: the mean and variance of every tile's test points
/// (indexed like `points`), by [`tile_cholesky`] per tile in parallel. `rho`: the tiles are
/// `grf`'s local maps (training points at cell centres, test points at the centres of cells split
/// `ρ × ρ`), so covariances come from a lattice table; `None` for arbitrary points.
/// Which factorisation [`tile_cholesky`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// The envelope where the kernel is compact and it saves at least half the flops, else dense.
    Auto,
    /// Always the dense factorisation (the bench's and tests' comparison).
    Dense,
    /// As `Auto`, but the envelope factorisation itself even for the large local maps that `Auto`
    /// runs by blocked band (`grf_band`): the bench's comparison.
    Envelope,
}

#[allow(
    clippy::too_many_arguments,
    reason = "grf_update's arguments plus the lattice and the layout"
)]
pub fn grf_update_cholesky(
    p: &GrfParams,
    tiles: &[GrfTile],
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    mean: &mut [f32],
    var: &mut [f32],
    rho: Option<u32>,
    layout: Layout,
    variance: bool,
) {
    let tiles = &tiles[..(p.n_tiles as usize).min(tiles.len())];
    // One table for the batch: offsets up to the widest local map.
    let table = rho.and_then(|r| {
        let widest = tiles
            .iter()
            .map(|t| extent(&points[t.point0 as usize..(t.point0 + t.n_points) as usize]))
            .fold(0.0, f64::max);
        CovTable::for_lattice(p, r, widest)
    });
    let results: Vec<(Vec<f64>, Vec<f64>)> = tiles
        .par_iter()
        .map(|t| tile_cholesky(p, t, points, obs, table.as_ref(), layout, variance))
        .collect();
    for (t, (m, v)) in tiles.iter().zip(results) {
        let first = (t.point0 + t.n_train) as usize;
        for (j, (mj, vj)) in m.iter().zip(&v).enumerate() {
            mean[first + j] = *mj as f32;
            var[first + j] = vj.max(0.0) as f32;
        }
    }
}

/// Covariances on a lattice of offsets: local-map points are cell centres (training) and sub-cell
/// centres (test), so every offset between two of them is a multiple of `1/(2ρ)` cells; the
/// kernel is evaluated once per lattice offset instead of once per pair (it was a third of the
/// solve's time). Offsets off the lattice or beyond the table fall back to the kernel.
pub struct CovTable {
    step: f64,
    half: i64,
    side: usize,
    values: Vec<f64>,
}

/// The largest coordinate span of a set of points.
fn extent(pts: &[[f32; 2]]) -> f64 {
    let b = pts
        .iter()
        .fold([f32::MAX, f32::MIN, f32::MAX, f32::MIN], |b, q| {
            [
                b[0].min(q[0]),
                b[1].max(q[0]),
                b[2].min(q[1]),
                b[3].max(q[1]),
            ]
        });
    ((b[1] - b[0]).max(b[3] - b[2])).max(0.0) as f64
}

impl CovTable {
    /// The table of `grf`'s local maps at refinement `rho` (lattice `1/(2ρ)`) for offsets up to
    /// `max_offset` cells; `None` when it would be unreasonably large (then the kernel is called).
    pub fn for_lattice(p: &GrfParams, rho: u32, max_offset: f64) -> Option<CovTable> {
        let step = 0.5 / rho.max(1) as f64;
        (max_offset / step < 2048.0).then(|| CovTable::new(p, step, max_offset))
    }

    fn new(p: &GrfParams, step: f64, max_offset: f64) -> CovTable {
        let half = (max_offset / step).ceil() as i64 + 1;
        let side = (2 * half + 1) as usize;
        let mut values = vec![0.0; side * side];
        for iy in 0..side {
            for ix in 0..side {
                let (dx, dy) = (
                    (ix as i64 - half) as f64 * step,
                    (iy as i64 - half) as f64 * step,
                );
                values[iy * side + ix] = grf_covariance(p, [0.0, 0.0], [dx as f32, dy as f32]);
            }
        }
        CovTable {
            step,
            half,
            side,
            values,
        }
    }

    /// Lattice positions of `pts` as linear table offsets `iy·side + ix` (`None` if any point is
    /// off the lattice): the covariance of two points is then one subtraction and one load
    /// ([`Lattice`]), which the local maps' band fill does `M·b` times.
    fn linear(&self, pts: &[[f32; 2]]) -> Option<Vec<isize>> {
        let side = self.side as isize;
        pts.iter()
            .map(|q| {
                let (fx, fy) = (q[0] as f64 / self.step, q[1] as f64 / self.step);
                let (ix, iy) = (fx.round(), fy.round());
                ((fx - ix).abs() < 1e-3 && (fy - iy).abs() < 1e-3)
                    .then_some(iy as isize * side + ix as isize)
            })
            .collect()
    }

    /// The covariances of one local map's points from the table (`None` if any point is off the
    /// lattice).
    fn lattice(&self, train: &[[f32; 2]], test: &[[f32; 2]]) -> Option<Lattice<'_>> {
        Some(Lattice {
            values: &self.values,
            // Offset 0 (the table's middle entry): `C(a, b)` is the entry at `b − a` from it.
            centre: self.half as isize * (self.side as isize + 1),
            train: self.linear(train)?,
            test: self.linear(test)?,
        })
    }
}

/// Whether local map `train` (with `q` test points) takes the envelope path, and if so its
/// training points in row-major order and their envelope (`cov(i, j)`: the kernel between
/// training points `i` and `j` in the given order). `None` for global kernels or when the dense
/// path is cheaper. The rule of [`tile_cholesky`], shared with `fieldmap bench --grf`.
pub fn envelope_choice(
    p: &GrfParams,
    train: &[[f32; 2]],
    q: usize,
    cov: impl Fn(usize, usize) -> f64,
) -> Option<(Vec<usize>, Vec<usize>)> {
    let support = y_support(p)?;
    // Row-major order (the local maps list their cells so unless truncated to MAX_TRAIN).
    let key = |q: &[f32; 2]| (q[1], q[0]);
    let mut order: Vec<usize> = (0..train.len()).collect();
    if !train.is_sorted_by(|a, b| key(a) <= key(b)) {
        order.sort_by(|&a, &b| {
            let (ka, kb) = (key(&train[a]), key(&train[b]));
            ka.0.total_cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
        });
    }
    let sorted: Vec<[f32; 2]> = order.iter().map(|&i| train[i]).collect();
    let first = envelope(&sorted, support, |i, j| cov(order[i], order[j]));
    let (env, dense) = envelope_flops(&first, q);
    (env <= ENVELOPE_SHARE * dense).then_some((order, first))
}

/// The envelope path pays when it needs at most this share of the dense path's flops: its loops
/// run at roughly half faer's dense rate (`fieldmap bench --grf`, benches/PERFORMANCE.md).
pub const ENVELOPE_SHARE: f64 = 0.5;

/// Covariances between one local map's points (training points `i`, `j`, test points `t`).
trait LocalCov: Sized {
    fn tt(&self, i: usize, j: usize) -> f64;
    fn ts(&self, i: usize, t: usize) -> f64;
    /// The same covariances with the training points taken in `order`.
    fn sorted(&self, order: &[usize]) -> Self;
    /// `tt(i, j)` for `i` in `rows`, into `out`.
    fn tt_col(&self, j: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        for (i, o) in rows.zip(out) {
            *o = self.tt(i, j);
        }
    }
    /// `ts(i, t)` for `i` in `rows`, into `out`.
    fn ts_col(&self, t: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        for (i, o) in rows.zip(out) {
            *o = self.ts(i, t);
        }
    }
}

/// [`LocalCov`] from the lattice table: the points as [`CovTable::linear`] offsets, so a
/// covariance is one subtraction and one load.
struct Lattice<'a> {
    values: &'a [f64],
    centre: isize,
    train: Vec<isize>,
    test: Vec<isize>,
}

impl LocalCov for Lattice<'_> {
    fn tt(&self, i: usize, j: usize) -> f64 {
        self.values[(self.train[j] - self.train[i] + self.centre) as usize]
    }

    fn ts(&self, i: usize, t: usize) -> f64 {
        self.values[(self.test[t] - self.train[i] + self.centre) as usize]
    }

    // The columns with the table, the column's offset and the rows' offsets held in locals: through
    // `tt` per entry the compiler reloaded them on every entry (it cannot tell the stores into
    // `out` from them), a third of the fill's time.
    fn tt_col(&self, j: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        lattice_col(
            self.values,
            self.train[j] + self.centre,
            &self.train[rows],
            out,
        );
    }

    fn ts_col(&self, t: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        lattice_col(
            self.values,
            self.test[t] + self.centre,
            &self.train[rows],
            out,
        );
    }

    fn sorted(&self, order: &[usize]) -> Self {
        Lattice {
            train: order.iter().map(|&i| self.train[i]).collect(),
            test: self.test.clone(),
            ..*self
        }
    }
}

/// `out[k] = values[base − rows[k]]`: one lattice column.
fn lattice_col(values: &[f64], base: isize, rows: &[isize], out: &mut [f64]) {
    for (o, &r) in out.iter_mut().zip(rows) {
        *o = values[(base - r) as usize];
    }
}

/// [`LocalCov`] by the kernel itself (points off the lattice, or no table).
struct Points<'a> {
    p: &'a GrfParams,
    train: Vec<[f32; 2]>,
    test: &'a [[f32; 2]],
}

impl LocalCov for Points<'_> {
    fn tt(&self, i: usize, j: usize) -> f64 {
        grf_covariance(self.p, self.train[i], self.train[j])
    }

    fn ts(&self, i: usize, t: usize) -> f64 {
        grf_covariance(self.p, self.train[i], self.test[t])
    }

    fn sorted(&self, order: &[usize]) -> Self {
        Points {
            train: order.iter().map(|&i| self.train[i]).collect(),
            ..*self
        }
    }
}

/// The band system's columns from a [`LocalCov`] in the envelope's order and the noise.
struct BandEntries<'a, C> {
    cov: &'a C,
    noise: &'a [f64],
}

impl<C: LocalCov> grf_band::Entries for BandEntries<'_, C> {
    fn a_col(&self, j: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        let start = rows.start;
        self.cov.tt_col(j, rows.clone(), out);
        if rows.contains(&j) {
            out[j - start] += self.noise[j];
        }
    }

    fn kts_col(&self, t: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
        self.cov.ts_col(t, rows, out);
    }
}

/// The envelope path of [`tile_cholesky`]: `None` where [`envelope_choice`] declines it, else the
/// posterior `(mean − μ₀, variance)`, itself `None` where `A` does not factor. The large local
/// maps by the blocked band ([`grf_band`]) unless `layout` asks for the envelope itself.
#[expect(
    clippy::too_many_arguments,
    reason = "tile_cholesky's inputs, split by point set"
)]
fn envelope_solve(
    p: &GrfParams,
    train: &[[f32; 2]],
    test: &[[f32; 2]],
    ob: &[[f32; 2]],
    cov: &impl LocalCov,
    layout: Layout,
    c0: f64,
    variance: bool,
) -> Option<Option<(Vec<f64>, Vec<f64>)>> {
    let (order, first) = envelope_choice(p, train, test.len(), |i, j| cov.tt(i, j))?;
    let sorted = cov.sorted(&order);
    let noise: Vec<f64> = order.iter().map(|&i| ob[i][1] as f64).collect();
    let mu0 = p.mu0 as f64;
    let resid: Vec<f64> = order.iter().map(|&i| ob[i][0] as f64 - mu0).collect();
    // Training points that can covary with test point t: within the support in y (the
    // envelope's own margin of 0.01 cells for f32 positions), a range of the sorted order.
    let support = y_support(p).expect("the envelope path has a compact kernel") + 0.01;
    let ys: Vec<f64> = order.iter().map(|&i| train[i][1] as f64).collect();
    let near = |t: usize| {
        let y = test[t][1] as f64;
        ys.partition_point(|&v| v < y - support)..ys.partition_point(|&v| v <= y + support)
    };
    let q = test.len();
    Some(
        if layout == Layout::Envelope || first.len() < grf_band::MIN_POINTS {
            let a = |i: usize, j: usize| {
                let c = sorted.tt(i, j);
                if i == j { c + noise[i] } else { c }
            };
            let kts = |i: usize, t: usize| sorted.ts(i, t);
            posterior_envelope(&first, a, &resid, q, kts, c0, variance, near)
        } else {
            let entries = BandEntries {
                cov: &sorted,
                noise: &noise,
            };
            grf_band::posterior(&first, &entries, &resid, q, c0, variance, near)
        },
    )
}

/// One local map by Cholesky (module docs) — by the envelope factorisation
/// ([`super::grf_envelope`]) where the kernel is compact and that saves enough flops, else dense;
/// the recursion where `K + Σ` does not factor.
pub fn tile_cholesky(
    p: &GrfParams,
    t: &GrfTile,
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    table: Option<&CovTable>,
    layout: Layout,
    variance: bool,
) -> (Vec<f64>, Vec<f64>) {
    let (m, n) = (t.n_train as usize, t.n_points as usize);
    let pts = &points[t.point0 as usize..t.point0 as usize + n];
    let (train, test) = pts.split_at(m);
    let mu0 = p.mu0 as f64;
    if m == 0 {
        return (
            vec![mu0; test.len()],
            test.iter().map(|&s| grf_covariance(p, s, s)).collect(),
        );
    }
    // Offsets between cell centres and sub-cell centres lie on the lattice 1/(2ρ) of the table.
    let lattice = table.and_then(|t| t.lattice(train, test));
    let ob = &obs[t.point0 as usize..t.point0 as usize + m];
    let c0 = grf_covariance(p, [0.0, 0.0], [0.0, 0.0]);
    if layout != Layout::Dense {
        let solved = match &lattice {
            Some(l) => envelope_solve(p, train, test, ob, l, layout, c0, variance),
            None => {
                let cov = Points {
                    p,
                    train: train.to_vec(),
                    test,
                };
                envelope_solve(p, train, test, ob, &cov, layout, c0, variance)
            }
        };
        match solved {
            Some(Some((dm, var))) => return (dm.into_iter().map(|d| mu0 + d).collect(), var),
            Some(None) => return grf_update_main(p, t, points, obs),
            None => {}
        }
    }
    let cov_tt = |i: usize, j: usize| match &lattice {
        Some(l) => l.tt(i, j),
        None => grf_covariance(p, train[i], train[j]),
    };
    let cov_ts = |i: usize, j: usize| match &lattice {
        Some(l) => l.ts(i, j),
        None => grf_covariance(p, train[i], test[j]),
    };
    let mut a = Mat::<f64>::zeros(m, m);
    for j in 0..m {
        for i in j..m {
            a[(i, j)] = cov_tt(i, j);
        }
        a[(j, j)] += ob[j][1] as f64;
    }
    let mut buf = MemBuffer::new(cholesky_in_place_scratch::<f64>(
        m,
        Par::Seq,
        Default::default(),
    ));
    let factored = cholesky_in_place(
        a.as_mut(),
        Default::default(),
        Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    );
    if factored.is_err() {
        return grf_update_main(p, t, points, obs);
    }
    let l = a.as_ref();
    let mut r = Mat::<f64>::zeros(m, 1);
    for i in 0..m {
        r[(i, 0)] = ob[i][0] as f64 - mu0;
    }
    solve_lower_triangular_in_place(l, r.as_mut(), Par::Seq);
    if !variance {
        // Mean only (see `posterior`): K_*Tᵀ L⁻ᵀ (L⁻¹ r); variances left at the prior's.
        solve_upper_triangular_in_place(l.transpose(), r.as_mut(), Par::Seq);
        let rc = r.col(0);
        let mean = (0..test.len())
            .map(|j| mu0 + (0..m).map(|i| cov_ts(i, j) * rc[i]).sum::<f64>())
            .collect();
        return (mean, vec![c0; test.len()]);
    }
    let mut v = Mat::<f64>::zeros(m, test.len());
    for j in 0..test.len() {
        for i in 0..m {
            v[(i, j)] = cov_ts(i, j);
        }
    }
    solve_lower_triangular_in_place(l, v.as_mut(), Par::Seq);
    let rc = r.col(0);
    let mean = (0..test.len())
        .map(|j| {
            mu0 + v
                .col(j)
                .iter()
                .zip(rc.iter())
                .map(|(a, b)| a * b)
                .sum::<f64>()
        })
        .collect();
    let var = (0..test.len())
        .map(|j| c0 - v.col(j).iter().map(|a| a * a).sum::<f64>())
        .collect();
    (mean, var)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::rng::SplitMix64;
    use kernels_ref::types::grf_kernel;

    #[test]
    fn the_lattice_table_gives_the_kernel_values() {
        // A grf-like local map: training cells at centres, test points at ρ = 3 sub-cells.
        let p = GrfParams {
            n_tiles: 1,
            kernel: grf_kernel::WENDLAND,
            ell: 3.0,
            sf2: 4.0,
            mu0: 0.5,
            ..GrfParams::default()
        };
        let mut pts = Vec::new();
        let mut obs = Vec::new();
        let mut rng = SplitMix64::new(3);
        for r in -3..7 {
            for c in -3..7 {
                if rng.uniform() < 0.6 {
                    pts.push([c as f32 + 0.5, r as f32 + 0.5]);
                    obs.push([rng.range(-6.0, 3.0) as f32, rng.range(0.1, 5.0) as f32]);
                }
            }
        }
        let m = pts.len();
        for qr in 0..12 {
            for qc in 0..12 {
                pts.push([(qc as f32 + 0.5) / 3.0, (qr as f32 + 0.5) / 3.0]);
                obs.push([0.0, 0.0]);
            }
        }
        let tile = GrfTile {
            point0: 0,
            n_train: m as u32,
            n_points: pts.len() as u32,
            scratch0: 0,
        };
        let table = CovTable::for_lattice(&p, 3, extent(&pts)).unwrap();
        let (ml, vl) = tile_cholesky(&p, &tile, &pts, &obs, Some(&table), Layout::Auto, true);
        let (mr, vr) = grf_update_main(&p, &tile, &pts, &obs);
        // Not 1e-9: the kernel on f32 positions sees the sub-cell centres (k + ½)/3 rounded to f32
        // (~1e-7 relative); the table evaluates the exact lattice offsets.
        for j in 0..ml.len() {
            assert!(
                (ml[j] - mr[j]).abs() < 1e-6 * (1.0 + mr[j].abs()) && (vl[j] - vr[j]).abs() < 1e-6,
                "point {j}: {} vs {}, {} vs {}",
                ml[j],
                mr[j],
                vl[j],
                vr[j]
            );
        }
    }

    #[test]
    fn cholesky_equals_the_recursion() {
        let mut rng = SplitMix64::new(77);
        for (kernel, ell) in [
            (grf_kernel::SE, 2.0),
            (grf_kernel::OU, 3.0),
            (grf_kernel::WENDLAND, 4.0),
        ] {
            for (m, t) in [(0, 4), (1, 3), (57, 40), (300, 64)] {
                let mut pts = Vec::new();
                let mut obs = Vec::new();
                for i in 0..m + t {
                    pts.push([rng.range(0.0, 14.0) as f32, rng.range(0.0, 14.0) as f32]);
                    obs.push(if i < m {
                        [rng.range(-8.0, 4.0) as f32, rng.range(0.05, 20.0) as f32]
                    } else {
                        [0.0, 0.0]
                    });
                }
                let p = GrfParams {
                    n_tiles: 1,
                    kernel,
                    ell,
                    sf2: 6.0,
                    mu0: -1.5,
                    ..GrfParams::default()
                };
                let tile = GrfTile {
                    point0: 0,
                    n_train: m as u32,
                    n_points: (m + t) as u32,
                    scratch0: 0,
                };
                let (mr, vr) = grf_update_main(&p, &tile, &pts, &obs);
                for layout in [Layout::Auto, Layout::Dense] {
                    let (mc, vc) = tile_cholesky(&p, &tile, &pts, &obs, None, layout, true);
                    for j in 0..t {
                        assert!(
                            (mc[j] - mr[j]).abs() < 1e-9 * (1.0 + mr[j].abs())
                                && (vc[j] - vr[j]).abs() < 1e-9 * 6.0,
                            "kernel {kernel}, M {m}, {layout:?}, point {j}: mean {} vs {}, var {} vs {}",
                            mc[j],
                            mr[j],
                            vc[j],
                            vr[j]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_envelope_factorisation_equals_the_dense_one_on_grf_like_local_maps() {
        // The calibrated grf's local maps on a real log: Wendland ℓ = 6 cells, margin 9, core 8
        // (a 26 × 26 window), partly observed, ρ = 1 and 3; one of them listed out of row order
        // (as a truncated local map is). Envelope (Auto) against dense: 1e-9.
        let mut rng = SplitMix64::new(2024);
        for (rho, shuffle, density) in [(1u32, false, 0.9), (3, false, 0.5), (1, true, 0.7)] {
            let p = GrfParams {
                n_tiles: 1,
                kernel: grf_kernel::WENDLAND,
                ell: 6.0,
                sf2: 2.4,
                mu0: -2.7,
                ..GrfParams::default()
            };
            let mut cells = Vec::new();
            for r in -9..17 {
                for c in -9..17 {
                    if rng.uniform() < density {
                        cells.push([c as f32 + 0.5, r as f32 + 0.5]);
                    }
                }
            }
            if shuffle {
                for i in (1..cells.len()).rev() {
                    let j = (rng.uniform() * (i + 1) as f64) as usize;
                    cells.swap(i, j.min(i));
                }
            }
            let m = cells.len();
            let mut pts = cells.clone();
            // Noise from 1/W: 1e-2 (a busy cell) to 1e6 (the floor W_MIN).
            let mut obs: Vec<[f32; 2]> = (0..m)
                .map(|_| {
                    [
                        rng.range(-8.0, 6.0) as f32,
                        10f64.powf(rng.range(-2.0, 6.0)) as f32,
                    ]
                })
                .collect();
            for qr in 0..8 * rho {
                for qc in 0..8 * rho {
                    pts.push([
                        (qc as f32 + 0.5) / rho as f32,
                        (qr as f32 + 0.5) / rho as f32,
                    ]);
                    obs.push([0.0, 0.0]);
                }
            }
            let tile = GrfTile {
                point0: 0,
                n_train: m as u32,
                n_points: pts.len() as u32,
                scratch0: 0,
            };
            let mut sorted = cells.clone();
            sorted.sort_by(|a, b| (a[1], a[0]).partial_cmp(&(b[1], b[0])).unwrap());
            let first = envelope(&sorted, 6.0, |i, j| {
                grf_covariance(&p, sorted[i], sorted[j])
            });
            let (env, dense) = envelope_flops(&first, pts.len() - m);
            assert!(
                env <= ENVELOPE_SHARE * dense,
                "the envelope path is taken: {env} vs {dense}"
            );
            let table = CovTable::for_lattice(&p, rho, extent(&pts));
            let (me, ve) = tile_cholesky(&p, &tile, &pts, &obs, table.as_ref(), Layout::Auto, true);
            let (md, vd) =
                tile_cholesky(&p, &tile, &pts, &obs, table.as_ref(), Layout::Dense, true);
            // Mean only (Newton's intermediate regressions): the same means by α = A⁻¹(y − μ₀),
            // on both layouts, to 1e-9 relative.
            let (me0, _) =
                tile_cholesky(&p, &tile, &pts, &obs, table.as_ref(), Layout::Auto, false);
            let (md0, _) =
                tile_cholesky(&p, &tile, &pts, &obs, table.as_ref(), Layout::Dense, false);
            for j in 0..me.len() {
                for (got, what) in [(me0[j], "envelope"), (md0[j], "dense")] {
                    assert!(
                        (got - md[j]).abs() < 1e-9 * (1.0 + md[j].abs()),
                        "ρ {rho}, point {j}: {what} mean-only {got} vs {}",
                        md[j]
                    );
                }
            }
            for j in 0..me.len() {
                assert!(
                    (me[j] - md[j]).abs() < 1e-9 * (1.0 + md[j].abs())
                        && (ve[j] - vd[j]).abs() < 1e-9 * 2.4,
                    "ρ {rho}, point {j}: mean {} vs {}, var {} vs {}",
                    me[j],
                    md[j],
                    ve[j],
                    vd[j]
                );
            }
        }
    }
}
