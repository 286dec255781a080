//! The envelope posterior of [`super::grf_envelope::posterior_envelope`] by a *blocked band*
//! Cholesky factorisation through faer's dense kernels: what the large local maps of the calibrated
//! `grf` run (issue 16: "a batched Cholesky path on the CPU through faer for large local maps").
//!
//! Why: the envelope factor computes each entry of `L` as one short dot product (rows ~100–400
//! long), which runs at about a third of faer's dense rate: loads and per-entry overhead, not
//! flops. With the training points in row-major order the envelope is nearly a band of half-width
//! `b = max_i (i − first[i])`, so the factor can run as LAPACK's `dpbtrf` does, on blocks of
//! [`NB`] columns: the diagonal block by faer's dense Cholesky, the panel below it (at most `b`
//! rows) by a triangular solve, the trailing window by one lower-triangular product — all dense
//! matrix kernels. The band's entries left of the envelope are zeros that stay zero in exact
//! arithmetic (no fill outside the envelope), so the factor is the envelope's, to rounding; the
//! band costs `M·b²/2` flops against the envelope's `Σ len²/2`, a few per cent more on these maps.
//! `[V | w] = L⁻¹ [K_T* | r]` for the variance runs by blocks too (a triangular solve and a product
//! per block; the mean is `Vᵀw`), and so do the two solves of the mean-only path.
//!
//! Storage: a dense column-major `M × M` matrix per thread, kept between calls, of which only the
//! band is written and factored: `8·M²` bytes (10 MB at `M` = 1156).

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::reborrow::{IntoConst, Reborrow, ReborrowMut};
use faer::{Accum, Mat, Par};

/// Columns per block: the diagonal blocks' factor and the panels' solves are `NB`-sized dense
/// kernels, the trailing update a rank-`NB` product (`fieldmap bench --grf` chose it; 32–96 are
/// within a few per cent of each other on the calibrated grf's maps).
pub const NB: usize = 32;

/// Smallest local map (training points) worth the blocked path: below it the envelope's dot
/// products are short enough that the blocks' call overhead does not pay.
pub const MIN_POINTS: usize = 256;

/// The entries the band posterior reads, a column at a time: a lattice table fills a column with
/// one subtraction and one load per entry (`grf_solve::Lattice`), where a per-entry closure paid
/// for its indirections on every one of the band's `M·(b + NB)` entries (a fifth of `grf`).
pub trait Entries {
    /// `A(i, j) = K(i, j) + [i = j]·σᵢ²` for the training points `i` in `rows` (`rows.start ≥ j`),
    /// into `out` (`rows.len()` long). Exact zeros left of the envelope (`j < first[i]`), as the
    /// compact kernels give by the envelope's construction (`grf_envelope::envelope`): the band's
    /// rows below the envelope are read as zeros, not cleared (checked in debug builds).
    fn a_col(&self, j: usize, rows: std::ops::Range<usize>, out: &mut [f64]);
    /// `K(i, t)` between the training points `i` in `rows` and test point `t`, into `out`.
    fn kts_col(&self, t: usize, rows: std::ops::Range<usize>, out: &mut [f64]);
}

/// [`super::grf_envelope::posterior_envelope`] by the blocked band factorisation (module docs): the same
/// posterior to rounding (tested to 1e-9 relative against it), the entries of `A` and `K_T*`
/// read through [`Entries`].
pub fn posterior(
    first: &[usize],
    entries: &impl Entries,
    resid: &[f64],
    q: usize,
    c0: f64,
    variance: bool,
    near: impl Fn(usize) -> std::ops::Range<usize>,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let m = first.len();
    // Half-width: row i couples with columns first[i] ..= i only.
    let b = first
        .iter()
        .enumerate()
        .map(|(i, &f)| i - f)
        .max()
        .unwrap_or(0);
    SCRATCH.with_borrow_mut(|l| {
        if l.nrows() < m {
            *l = Mat::zeros(m, m);
        }
        let l = l.as_mut().submatrix_mut(0, 0, m, m);
        solve(l, first, entries, resid, q, c0, variance, near, b)
    })
}

thread_local! {
    /// The band's dense column-major storage, per thread, kept between calls (clearing `8·M²`
    /// bytes per local map cost ~5 % of `grf`): only the band is written and read (`solve`).
    static SCRATCH: std::cell::RefCell<Mat<f64>> = std::cell::RefCell::new(Mat::zeros(0, 0));
}

/// [`posterior`] on the scratch `l` (at least `M × M`), band half-width `b`.
#[expect(
    clippy::too_many_arguments,
    reason = "posterior's arguments and the band's storage"
)]
fn solve(
    mut l: faer::MatMut<'_, f64>,
    first: &[usize],
    entries: &impl Entries,
    resid: &[f64],
    q: usize,
    c0: f64,
    variance: bool,
    near: impl Fn(usize) -> std::ops::Range<usize>,
    b: usize,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let m = first.len();
    // Column j holds rows j .. j + b + NB: the band, and the zeros beyond it that the blocks read
    // (a panel's rows reach k1 + b below a block of columns k0 .. k1, k1 ≤ j + NB). Written whole,
    // column by column (contiguous); nothing outside is ever read, so stale values may stay there.
    for j in 0..m {
        let col = l
            .rb_mut()
            .col_mut(j)
            .try_as_col_major_mut()
            .expect("contiguous");
        let rows = j..(j + b + NB).min(m);
        let col = &mut col.as_slice_mut()[rows.clone()];
        entries.a_col(j, rows.clone(), col);
        debug_assert!(
            rows.zip(col.iter())
                .all(|(i, &c)| first[i] <= j || c == 0.0),
            "column {j}: non-zero entries left of the envelope"
        );
    }
    let mut buf = MemBuffer::new(cholesky_in_place_scratch::<f64>(
        NB,
        Par::Seq,
        Default::default(),
    ));
    let mut k0 = 0;
    while k0 < m {
        let k1 = (k0 + NB).min(m);
        let e = (k1 + b).min(m); // rows below the block that couple with it: k1 .. e
        let (nb, nr) = (k1 - k0, e - k1);
        let lv = l.rb_mut();
        let (_, right) = lv.split_at_col_mut(k0);
        let (block_cols, trailing) = right.split_at_col_mut(nb);
        let (_, below_diag) = block_cols.split_at_row_mut(k0);
        let (mut diag, rest) = below_diag.split_at_row_mut(nb);
        let mut panel = rest.subrows_mut(0, nr);
        if cholesky_in_place(
            diag.rb_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        )
        .is_err()
        {
            return None;
        }
        // L21 = A21 L11⁻ᵀ, i.e. L21ᵀ = L11⁻¹ A21ᵀ.
        solve_lower_triangular_in_place(diag.rb(), panel.rb_mut().transpose_mut(), Par::Seq);
        // A22 −= L21 L21ᵀ over the trailing window (lower triangle).
        let window = trailing.submatrix_mut(k1, 0, nr, nr);
        tri_matmul(
            window,
            BlockStructure::TriangularLower,
            Accum::Add,
            panel.rb(),
            BlockStructure::Rectangular,
            panel.rb().transpose(),
            BlockStructure::Rectangular,
            -1.0,
            Par::Seq,
        );
        k0 = k1;
    }
    let l = l.into_const();
    let mut out = (vec![0.0; q], vec![c0; q]);
    if !variance {
        // α = L⁻ᵀ L⁻¹ r, then the mean over the training points near each test point (as the
        // envelope path: the skipped terms are exact zeros).
        let mut r = Mat::<f64>::from_fn(m, 1, |i, _| resid[i]);
        forward_blocks(l, b, r.as_mut());
        backward_blocks(l, b, r.as_mut());
        let r = r.col(0).try_as_col_major().expect("contiguous").as_slice();
        let mut k = vec![0.0; m];
        for (t, mt) in out.0.iter_mut().enumerate() {
            let rows = near(t);
            let k = &mut k[..rows.len()];
            entries.kts_col(t, rows.clone(), k);
            // Eight partial sums: a serial sum ran at one add per four cycles (its latency).
            *mt = super::grf_envelope::dot::<false>(k, &r[rows]);
        }
        return Some(out);
    }
    // [V | w] = L⁻¹ [K_T* | r] in one blocked solve: the mean is Vᵀ w, the variance c0 − ‖V_:t‖².
    let mut v = Mat::<f64>::zeros(m, q + 1);
    for t in 0..=q {
        let col = v.col_mut(t).try_as_col_major_mut().expect("contiguous");
        let col = col.as_slice_mut();
        if t < q {
            entries.kts_col(t, 0..m, col);
        } else {
            col.copy_from_slice(resid);
        }
    }
    forward_blocks(l, b, v.as_mut());
    let (vq, w) = v.as_ref().split_at_col(q);
    let mut mean = Mat::<f64>::zeros(q, 1);
    matmul(
        mean.as_mut(),
        Accum::Replace,
        vq.transpose(),
        w,
        1.0,
        Par::Seq,
    );
    for t in 0..q {
        out.0[t] = mean[(t, 0)];
        out.1[t] = c0 - vq.col(t).squared_norm_l2();
    }
    Some(out)
}

/// `X ← L⁻¹ X` for the band factor `l` (half-width `b`) by blocks of [`NB`] rows:
/// `X1 ← L11⁻¹ X1`, then `X2 −= L21 X1` over the rows the block's panel reaches.
fn forward_blocks(l: faer::MatRef<'_, f64>, b: usize, mut x: faer::MatMut<'_, f64>) {
    let m = l.nrows();
    let mut k0 = 0;
    while k0 < m {
        let k1 = (k0 + NB).min(m);
        let e = (k1 + b).min(m);
        let diag = l.submatrix(k0, k0, k1 - k0, k1 - k0);
        let panel = l.submatrix(k1, k0, e - k1, k1 - k0);
        let (_, below) = x.rb_mut().split_at_row_mut(k0);
        let (mut x1, rest) = below.split_at_row_mut(k1 - k0);
        solve_lower_triangular_in_place(diag, x1.rb_mut(), Par::Seq);
        matmul(
            rest.subrows_mut(0, e - k1),
            Accum::Add,
            panel,
            x1.rb(),
            -1.0,
            Par::Seq,
        );
        k0 = k1;
    }
}

/// `X ← L⁻ᵀ X` for the band factor `l` (half-width `b`) by blocks of [`NB`] rows from the last:
/// `X1 −= L21ᵀ X2` over the rows below the block that its panel couples, then `X1 ← L11⁻ᵀ X1`.
fn backward_blocks(l: faer::MatRef<'_, f64>, b: usize, mut x: faer::MatMut<'_, f64>) {
    let m = l.nrows();
    let mut k1 = m;
    while k1 > 0 {
        // Any partition works: a block's panel reaches b rows below it, within the stored band.
        let k0 = k1.saturating_sub(NB);
        let e = (k1 + b).min(m);
        let diag = l.submatrix(k0, k0, k1 - k0, k1 - k0);
        let panel = l.submatrix(k1, k0, e - k1, k1 - k0);
        let (_, below) = x.rb_mut().split_at_row_mut(k0);
        let (mut x1, rest) = below.split_at_row_mut(k1 - k0);
        matmul(
            x1.rb_mut(),
            Accum::Add,
            panel.transpose(),
            rest.rb().subrows(0, e - k1),
            -1.0,
            Par::Seq,
        );
        solve_upper_triangular_in_place(diag.transpose(), x1.rb_mut(), Par::Seq);
        k1 = k0;
    }
}

#[cfg(test)]
mod tests {
    use kernels_ref::rng::SplitMix64;

    use super::*;

    /// [`Entries`] from the per-entry closures of `posterior_envelope`: `a(i, j)` and
    /// `kts(i, t)`.
    struct Closures<A, K>(A, K);

    impl<A: Fn(usize, usize) -> f64, K: Fn(usize, usize) -> f64> Entries for Closures<A, K> {
        fn a_col(&self, j: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
            for (i, o) in rows.zip(out) {
                *o = (self.0)(i, j);
            }
        }

        fn kts_col(&self, t: usize, rows: std::ops::Range<usize>, out: &mut [f64]) {
            for (i, o) in rows.zip(out) {
                *o = (self.1)(i, t);
            }
        }
    }

    /// Against the envelope path on random local maps of a compact kernel: points on a jittered
    /// grid with holes (sizes 1 … 700, off the block size), a triangle-like covariance of radius
    /// 2.5–6 cells, noise 0.05–2; mean and variance within 1e-9 relative to `1 + |value|`.
    #[test]
    fn equals_the_envelope_posterior() {
        let mut rng = SplitMix64::new(41);
        for case in 0..40 {
            let w = 1 + (rng.uniform() * 34.0) as usize;
            let keep = rng.range(0.3, 1.0);
            let mut pts: Vec<[f32; 2]> = Vec::new();
            for y in 0..w {
                for x in 0..w {
                    if rng.uniform() < keep || pts.is_empty() {
                        pts.push([x as f32, y as f32]);
                    }
                }
            }
            let m = pts.len();
            let ell = rng.range(2.5, 6.0);
            let noise: Vec<f64> = (0..m).map(|_| rng.range(0.05, 2.0)).collect();
            let k = |p: [f32; 2], q: [f32; 2]| {
                let d = (((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)) as f64).sqrt() / ell;
                if d < 1.0 {
                    1.5 * (1.0 - d).powi(4) * (4.0 * d + 1.0)
                } else {
                    0.0
                }
            };
            let cov = |i: usize, j: usize| k(pts[i], pts[j]) + if i == j { noise[i] } else { 0.0 };
            let first = super::super::grf_envelope::envelope(&pts, ell, |i, j| k(pts[i], pts[j]));
            let tests: Vec<[f32; 2]> = (0..17)
                .map(|_| {
                    [
                        rng.range(0.0, w as f64) as f32,
                        rng.range(0.0, w as f64) as f32,
                    ]
                })
                .collect();
            let resid: Vec<f64> = (0..m).map(|_| rng.range(-3.0, 3.0)).collect();
            let kts = |i: usize, t: usize| k(pts[i], tests[t]);
            let near = |_t: usize| 0..m;
            for variance in [false, true] {
                let want = super::super::grf_envelope::posterior_envelope(
                    &first, cov, &resid, 17, kts, 1.5, variance, near,
                )
                .expect("SPD");
                let got = posterior(&first, &Closures(cov, kts), &resid, 17, 1.5, variance, near)
                    .expect("SPD");
                for t in 0..17 {
                    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * (1.0 + y.abs());
                    assert!(
                        close(got.0[t], want.0[t]) && close(got.1[t], want.1[t]),
                        "case {case} (m {m}, ell {ell:.2}, variance {variance}), test {t}: \
                         {:?} vs {:?}",
                        (got.0[t], got.1[t]),
                        (want.0[t], want.1[t])
                    );
                }
            }
        }
    }

    /// Not positive definite: `None`, as the envelope path.
    #[test]
    fn an_indefinite_system_is_refused() {
        let first = vec![0, 0, 0];
        let a = |i: usize, j: usize| if i == j { 1.0 } else { 2.0 };
        let got = posterior(
            &first,
            &Closures(a, |_, _| 1.0),
            &[1.0; 3],
            1,
            1.0,
            true,
            |_| 0..3,
        );
        assert!(got.is_none());
    }
}
